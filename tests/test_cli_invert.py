"""`jaxctc invert`: the command-line path to the open-loop inputs of one task, stable inversion
for a non-minimum-phase one (issue 37)."""

import numpy as np

from jaxctc._cli import main

USER_MODEL = '''
import jaxctc


def massive_tip():
    """The cart-pole with a massive rod (m_bar = 0.2 kg), task: the tip x_tip (non-minimum phase)."""
    ex = jaxctc.models.get("cartpole", m_bar=0.2)
    return ex.replace(servo=ex.tasks["noncollocated"], name="cartpole_massive_tip")
'''


def test_invert_non_minimum_phase_task_by_stable_inversion(tmp_path, capsys):
    """A user model file whose task is non-minimum phase: `invert` picks stable inversion (names the
    unstable eigenvalue), exit 0, every sample SUCCESS, and the force acts before the tip moves
    (pre-actuation: t < 0 on the extended grid, where the task still rests at its start; a causal
    input is exactly zero there)."""
    path = tmp_path / "nmp.py"
    path.write_text(USER_MODEL)
    out = tmp_path / "out"
    code = main(["invert", "--model", f"{path}:massive_tip", "--dt", "0.02", "--out", str(out)])
    captured = capsys.readouterr()
    text = captured.out
    assert code == 0, text + captured.err
    assert "non-minimum phase (zero-dynamics eigenvalue 15.3" in text and "stable inversion" in text
    data = np.load(out / "trajectory.npz")
    assert (data["status"] == 0).all()
    t, u = data["t"], data["u"][:, 0]
    assert t[0] < 0 and np.max(np.abs(u[t < 0])) > 0.05 * np.max(np.abs(u))
    assert (out / "inputs.png").stat().st_size > 0


def test_invert_minimum_phase_task_uses_the_automatic_rule(tmp_path, capsys):
    """The shipped crane's default task (orthogonal, marginal zero dynamics): the automatic rule of
    `inverse_dynamics` (its method and reason printed), on the task's own grid from t = 0."""
    code = main(["invert", "--model", "crane", "--dt", "0.05", "--horizon", "1.0", "--out", str(tmp_path)])
    captured = capsys.readouterr()
    text = captured.out
    assert code == 0, text + captured.err
    assert "jaxctc invert: crane: Multipliers" in text
    assert np.load(tmp_path / "trajectory.npz")["t"][0] == 0.0


def test_invert_unknown_task_is_a_usage_error(tmp_path, capsys):
    assert main(["invert", "--model", "crane", "--task", "nope", "--out", str(tmp_path)]) == 2
    assert "model 'crane' has no task 'nope'" in capsys.readouterr().err
