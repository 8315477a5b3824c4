"""jaxctc.plot: smoke tests on real (short) rollouts with the Agg backend; axes labelled with the
model's coordinate, input and constraint names."""


import matplotlib

matplotlib.use("Agg")

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

import jaxctc  # noqa: E402
from jaxctc import models, plot  # noqa: E402


@pytest.fixture(scope="module")
def crane():
    return models.get("crane")


@pytest.fixture(scope="module")
def rollout(crane):
    ctrl = jaxctc.LagrangeCTC(crane.model, crane.servo)
    ts = jnp.linspace(0.0, 0.3, 16)
    return jaxctc.closed_loop(crane.model, ctrl, crane.q0 + jnp.array([0.0, 0.0, 0.0, 1e-3, 0.0, 1e-3]), crane.qd0, ts)


@pytest.fixture(scope="module")
def traj(crane):
    ts = jnp.linspace(0.0, 0.3, 16)
    # 16 samples at 20 ms: the accuracy monitor flags the tiny fan thrust (labels are tested here)
    return jaxctc.inverse_dynamics(crane.model, crane.servo, ts, crane.q0, crane.qd0, method=jaxctc.Discretization(), throw=False)


def _legend_texts(fig):
    out = []
    for ax in fig.axes:
        leg = ax.get_legend()
        if leg is not None:
            out += [t.get_text() for t in leg.get_texts()]
    return out


def _check_saves(fig, tmp_path, name):
    assert isinstance(fig, Figure)
    p = tmp_path / f"{name}.png"
    fig.savefig(p, dpi=50)
    assert p.stat().st_size > 1000


def test_trajectory_labels(crane, traj, rollout, tmp_path):
    names_q = crane.model.name_of("q", 6)
    names_u = crane.model.name_of("u", 4)
    names_phi = crane.model.name_of("phi", 1)
    for i, data in enumerate((traj, rollout)):
        fig = plot.plot_trajectory(data, crane.model, which=("q", "u", "lam"))
        texts = _legend_texts(fig)
        for n in names_q + names_u:
            assert n in texts
        assert any(names_phi[0] in t for t in texts)
        assert [ax.get_xlabel() for ax in fig.axes][-1] == "time t [s]"
        ylabels = [ax.get_ylabel() for ax in fig.axes]
        assert any("q" in y for y in ylabels) and any("u" in y for y in ylabels)
        _check_saves(fig, tmp_path, f"traj{i}")
    # the names come from the model (x_P2, ..., F12, ...), not generic indices
    assert names_q[0] == "x_P2" and names_u[0] == "F12"
    fig = plot.plot_trajectory(rollout, crane, which=("qd", "servo_error", "constraint_error"))
    assert "x_P2'" in _legend_texts(fig)
    with pytest.raises(ValueError, match="unknown field"):
        plot.plot_trajectory(rollout, crane.model, which=("nope",))


def test_errors_log_scale(crane, rollout, tmp_path):
    fig = plot.plot_errors(rollout, crane.model)
    assert all(ax.get_yscale() == "log" for ax in fig.axes)
    texts = _legend_texts(fig)
    assert any("payload" in t for t in texts) and any("σ1" in t for t in texts)
    # exact zeros are floored, not lost
    for ax in fig.axes:
        for line in ax.get_lines():
            y = np.asarray(line.get_ydata(), float)
            assert np.all(y[np.isfinite(y)] >= plot.ERROR_FLOOR)
    _check_saves(fig, tmp_path, "errors")


def _fake_result(B=20, seed=0):
    rng = np.random.default_rng(seed)
    status = np.zeros(B, np.int32)
    status[:3] = [int(jaxctc.Status.NOT_CONVERGED), int(jaxctc.Status.NONFINITE), int(jaxctc.Status.NONFINITE)]
    rms = 10 ** rng.uniform(-6, -2, B)
    rms[1] = np.nan
    metrics = dict(servo_rms=rms, servo_max=2 * rms, status=status, first_failure=np.where(status > 0, 3, -1))
    return jaxctc.BatchResult(metrics=metrics, ts=np.linspace(0, 1, 11))


def test_batch_views(tmp_path):
    res = _fake_result()
    fig = plot.plot_status_counts(res)
    labels = [t.get_text() for t in fig.axes[0].get_xticklabels()]
    assert labels == [s.name for s in jaxctc.Status]
    heights = [p.get_height() for p in fig.axes[0].patches]
    assert heights[0] == 17 and heights[int(jaxctc.Status.NONFINITE)] == 2
    _check_saves(fig, tmp_path, "status")
    fig = plot.plot_error_distribution(res)
    assert fig.axes[0].get_xscale() == "log"
    _check_saves(fig, tmp_path, "dist")
    v = np.linspace(0.0, 1.0, len(res))
    fig = plot.plot_error_vs_parameter(res, v, "mass ratio")
    assert fig.axes[0].get_xlabel() == "mass ratio"
    _check_saves(fig, tmp_path, "scatter")
    fig = plot.plot_error_vs_parameter(res, v, "a", values2=v[::-1], name2="b", bins=3)
    assert len(fig.axes) == 3 and fig.axes[1].get_ylabel() == "b"  # scatter, heat map, colour bar
    _check_saves(fig, tmp_path, "heat")
    with pytest.raises(ValueError):
        plot.plot_error_vs_parameter(res, v[:3], "x")


def test_batch_views_on_evaluate(crane):
    tasks = jaxctc.TaskSet.from_example(crane, 2)
    ctrl = jaxctc.LagrangeCTC(crane.model, crane.servo)
    res = jaxctc.evaluate(crane.model, ctrl, tasks, jnp.linspace(0.0, 0.1, 6), progress=False)
    assert isinstance(plot.plot_status_counts(res), Figure)
    assert isinstance(plot.plot_error_distribution(res), Figure)
    assert isinstance(plot.plot_error_vs_parameter(res, [0.0, 1.0], "i"), Figure)


def test_mechanism_drawings(crane, rollout, tmp_path):
    d = crane.mechanism.drawing()
    p = crane.model.params
    fig = plot.draw_mechanism(None, d, rollout.q[0], p, u=rollout.u[0])
    ax = fig.axes[0]
    # 1 bar (thick), 3 cables (thin), 4 points, 1 thruster arrow
    widths = sorted(line.get_linewidth() for line in ax.get_lines() if len(line.get_xdata()) == 2)
    assert widths[-1] >= 5 and sum(w < 4 for w in widths) >= 3
    _check_saves(fig, tmp_path, "draw")
    fig = plot.draw_mechanism(None, d, rollout.q[0], p)  # no inputs: unit-length force arrows
    assert any(type(c).__name__ == "Annotation" for c in fig.axes[0].get_children())
    fig = plot.plot_snapshots(d, rollout, p, n=4)
    assert len(fig.axes) == 4 and fig.axes[0].get_title().startswith("t = 0.00")
    _check_saves(fig, tmp_path, "snap")
    gif = tmp_path / "sub" / "crane.gif"
    fig = plot.animate(d, rollout, p, gif, fps=10, max_frames=5)
    assert isinstance(fig, Figure) and gif.stat().st_size > 1000
    from PIL import Image

    with Image.open(gif) as im:
        assert im.n_frames >= 2


def test_other_drawings(tmp_path):
    for name in ("cartpole", "trolley_crane", "fivebar", "planar_arm"):
        ex = models.get(name)
        fig = plot.draw_mechanism(None, ex.mechanism.drawing(), ex.q0, ex.model.params)
        _check_saves(fig, tmp_path, name)


def test_plot_tuning(tmp_path):
    class R:
        loss_history = np.array([1.0, 0.5, 0.2])
        val_steps = np.array([0, 3])
        val_history = np.array([1.1, 0.3])
        gains = {"controller.k_beta": np.array(120.0)}
        initial_gains = {"controller.k_beta": np.array(100.0)}

    fig = plot.plot_tuning(R())
    assert fig.axes[0].get_yscale() == "log"
    _check_saves(fig, tmp_path, "tuning")


def test_public_figure(tmp_path):
    """`plot.figure`: an empty Figure with an Agg canvas, no pyplot figure manager (the helper the
    notebooks use for their own plots)."""
    fig = plot.figure((3.0, 2.0), dpi=50)
    assert tuple(fig.get_size_inches()) == (3.0, 2.0) and fig.dpi == 50
    assert type(fig.canvas).__name__ == "FigureCanvasAgg" and fig.canvas.manager is None
    fig.subplots().plot([0, 1], [1, 0])
    _check_saves(fig, tmp_path, "figure")


def test_names_and_units_of_the_example(crane, traj, rollout):
    """An Example labels the servo errors with its task's names (x_C, ...) and the axes with SI
    units; every Trajectory kind is accepted (inverse_dynamics, closed_loop)."""
    for data in (traj, rollout):
        fig = plot.plot_errors(data, crane)
        assert fig.axes[0].get_ylabel() == "|σ| servo error [m]"
        assert "|x_C|" in _legend_texts(fig) and fig.axes[1].get_ylabel() == "|φ| constraint error [m^2]"
    fig = plot.plot_trajectory(rollout, crane, which=("q", "qd", "u"))
    assert [ax.get_ylabel() for ax in fig.axes] == ["coordinates q [m]", "velocities q' [m/s]", "inputs u [N]"]
    fig = plot.plot_servo_outputs([rollout], crane.servo)
    assert [ax.get_ylabel() for ax in fig.axes] == ["Δx_C [m]", "Δz_C [m]", "Δh_cc [m]", "Δdz_34 [m]"]
    fig = plot.plot_servo_outputs(rollout, crane.tasks["output"])  # output form: absolute h(q), p(t)
    assert fig.axes[0].get_ylabel() == "x_C [m]"
