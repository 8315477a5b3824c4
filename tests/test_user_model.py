"""A mechanism of the user's (not shipped) end to end: `--model FILE.py:FACTORY` through evaluate,
tune and stability, its names and units in the tables and plots, the loader's one-line errors, and
the validation of names and units (issue 34)."""

import json
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
from jaxctc import plot
from jaxctc._batch.evaluate import load
from jaxctc._cli import main
from jaxctc._cli._user_model import load_model

#: a point mass on a spring, pushed by a force along x and one along z (n = 2, m = 0, l = 2): a
#: small fully actuated mechanism with its own names and units
USER_MODEL = textwrap.dedent('''
    import jax.numpy as jnp
    import jaxctc


    def forces(q, qd, t, p):  # C of (3.1): spring k, damper c, gravity
        return p["k"] * q + p["c"] * qd + jnp.stack([0.0, p["m_mass"] * 9.81])


    def mass(q, p):
        return p["m_mass"] * jnp.eye(2, dtype=q.dtype)


    def sigma(q, t, ref):
        return q - jaxctc.models.rest_to_rest(t, ref["start"], ref["target"], ref["T"])


    def make():
        model = jaxctc.Model(mass=mass, forces=forces, inputs=jnp.eye(2),
                             params={"m_mass": jnp.array(0.5), "k": jnp.array(20.0), "c": jnp.array(0.4)},
                             names={"q": ("x_mass", "z_mass"), "u": ("F_push", "F_lift")},
                             units={"q": ("m", "m"), "u": ("N", "N")})
        ref = {"start": jnp.array([0.0, -0.2]), "target": jnp.array([0.05, -0.15]), "T": jnp.array(0.3)}
        servo = jaxctc.ServoConstraint(sigma, ref, names=("x_goal", "z_goal"), units=("mm_test", "mm_test"))
        q0 = jnp.array([0.0, -0.2])
        return jaxctc.models.example(model, servo, q0, None, 0.4, name="spring_mass")


    def broken():
        raise ValueError("no spring today")


    def not_an_example():
        return 42
''')


@pytest.fixture(autouse=True)
def _no_cache(monkeypatch):
    monkeypatch.setenv("JAXCTC_NO_CACHE", "1")


@pytest.fixture(scope="module")
def user_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("user") / "spring_mass.py"
    path.write_text(USER_MODEL)
    return str(path)


def one_error_line(capsys):
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


def test_evaluate_a_user_model(user_file, tmp_path, capsys):
    """evaluate --model FILE.py:make: exit 0, the user's names and units in the scenario, the table
    and the result's metadata; the plots are written; the same Example object on a second load."""
    out = tmp_path / "ev"
    rc = main(["evaluate", "--model", f"{user_file}:make", "--tasks", "3", "--horizon", "0.2", "--dt", "0.01",
               "--keep", "2", "--target-radius", "0.01", "--no-progress", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "Scenario: 3 tasks of spring_mass" in text and "x_goal [mm_test]" in text
    assert "auto -> lagrange" in text  # the structure was computed at the start (none stored)
    table = text[text.index("metric (ok tasks)"):]
    assert table.split()[4:9] == ["p0", "p50", "p90", "p99", "p100"]
    assert "rms x_goal" in table and "|F_push| peak" in table and "mm_test" in table and " N " in table
    assert "settling_time" not in table
    res = load(out / "result.npz")
    assert res.meta["model"] == "spring_mass" and res.meta["servo_names"] == ["x_goal", "z_goal"]
    assert res.meta["servo_units"] == ["mm_test"] * 2 and res.meta["input_units"] == ["N", "N"]
    for name in ("servo_rms_hist.png", "servo_error_kept.png", "servo_outputs.png"):
        assert (out / name).stat().st_size > 1000
    assert not (out / "animation.gif").exists()  # no Mechanism: no drawing
    ex = load_model(f"{user_file}:make")
    assert load_model(f"{user_file}:make") is ex
    # the plots of the same Example carry the names and units
    fig = plot.plot_errors(res.trajectory(0), ex)
    assert fig.axes[0].get_ylabel() == "|σ| servo error [mm_test]"
    legend = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert legend == ["|x_goal|", "|z_goal|"]
    fig = plot.plot_trajectory(res.trajectory(1), ex, which=("q", "qd", "u", "servo_error"))
    assert [ax.get_ylabel() for ax in fig.axes] == ["coordinates q [m]", "velocities q' [m/s]", "inputs u [N]",
                                                    "servo error σ [mm_test]"]
    fig = plot.plot_servo_outputs(res.trajectory(0), ex.servo)
    assert [ax.get_ylabel() for ax in fig.axes] == ["Δx_goal [mm_test]", "Δz_goal [mm_test]"]
    assert plot.plot_error_distribution(res).axes[0].get_xlabel() == "servo error |σ| [mm_test]"


def test_tune_and_stability_of_a_user_model(user_file, tmp_path, capsys):
    """tune and stability take the same --model FILE.py:FACTORY: exit 0, their files written."""
    out = tmp_path / "tune"
    rc = main(["tune", "--model", f"{user_file}:make", "--tasks", "1", "--steps", "1", "--t-final", "0.05",
               "--no-progress", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "auto -> lagrange (spring_mass/default" in text
    hist = json.loads((out / "history.json").read_text())
    assert hist["model"] == "spring_mass" and len(hist["loss_history"]) == 1
    out = tmp_path / "stab"
    rc = main(["stability", "--model", f"{user_file}:make", "--grid", "k_alpha=2:20:2", "k_beta=4:100:2",
               "--dt", "0.02", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "jaxctc stability: spring_mass (default)" in text and (out / "stability_chart.png").stat().st_size > 1000


@pytest.mark.parametrize("suffix, needles", [
    (":make_it", ["has no attribute 'make_it'", "make"]),
    (":broken", ["broken() raised ValueError: no spring today"]),
    (":not_an_example", ["not_an_example() returned int", "jaxctc.models.Example"]),
    (":", ["expected FILE.py:FACTORY"]),
])
def test_user_model_mistakes_exit_2(suffix, needles, user_file, tmp_path, capsys):
    for cmd in (["evaluate"], ["tune"], ["stability"]):
        rc = main([*cmd, "--model", user_file + suffix, "--out", str(tmp_path)])
        line = one_error_line(capsys)
        assert rc == 2 and line.startswith(f"jaxctc {cmd[0]}: error: --model {user_file}{suffix}"), line
        for needle in needles:
            assert needle in line, line


def test_missing_file_and_module_exit_2(tmp_path, capsys):
    missing = str(tmp_path / "nowhere.py")
    assert main(["evaluate", "--model", f"{missing}:make", "--out", str(tmp_path)]) == 2
    assert f"file {missing!r} not found" in one_error_line(capsys)
    assert main(["stability", "--model", "no_such_pkg.models:make", "--out", str(tmp_path)]) == 2
    assert "no module named 'no_such_pkg'" in one_error_line(capsys)
    assert main(["evaluate", "--model", "nope", "--out", str(tmp_path)]) == 2
    line = one_error_line(capsys)
    assert "unknown model 'nope'" in line and "FILE.py:FACTORY" in line


def test_module_factory(capsys, tmp_path):
    """package.module:FACTORY: a shipped module's factory loads like a file's."""
    ex = load_model("jaxctc.models.planar_arm:planar_arm")
    assert isinstance(ex, jaxctc.models.Example) and ex.servo.names == ("x_tip", "z_tip")


def _sigma2(q, t, p):
    return q[:2]


def test_servo_names_and_units_validated():
    """names/units: tuples of strings, static (not leaves), lengths checked against l."""
    s = jaxctc.ServoConstraint(_sigma2, {"a": jnp.ones(2)}, names=["x_tip", "z_tip"], units=("m", "m"))
    assert s.names == ("x_tip", "z_tip") and s.units == ("m", "m")
    import jax

    assert len(jax.tree_util.tree_leaves(s)) == 1  # only the params' array
    assert jax.tree_util.tree_unflatten(*reversed(jax.tree_util.tree_flatten(s))).names == ("x_tip", "z_tip")
    with pytest.raises(TypeError, match="argument 'names' must be a sequence of strings"):
        jaxctc.ServoConstraint(_sigma2, None, names="x_tip")
    with pytest.raises(TypeError, match="argument 'units' must hold strings only"):
        jaxctc.ServoConstraint(_sigma2, None, units=("m", 1))
    with pytest.raises(ValueError, match=r"argument 'units' must have 2 entries .*got 1"):
        jaxctc.ServoConstraint(_sigma2, None, names=("a", "b"), units=("m",))
    ex = jaxctc.models.get("planar_arm")  # l = 2
    bad = jaxctc.ServoConstraint(_sigma2, None, names=("a", "b", "c"))
    with pytest.raises(ValueError, match=r"argument 'servo.names' must have 2 entries \(one per servo-constraint, "
                                         r"l = 2\), got 3"):
        jaxctc._model.validate_servo(bad, ex.q0, ex.dims, "here")
    out = jaxctc.ServoConstraint.output(lambda q, p: q[:2], lambda t, p: jnp.zeros(2), names=("a", "b"),
                                        units=("m", "rad"))
    assert out.kind == "output" and out.units == ("m", "rad")
    co = jaxctc.ServoConstraint.coordinates(np.eye(4)[:, :2], lambda t, p: jnp.zeros(2), names=("x_e", "z_e"))
    assert co.names == ("x_e", "z_e")


def test_model_units_validated():
    ex = jaxctc.models.get("crane")
    assert ex.model.unit_of("q", 6) == ("m",) * 6 and ex.model.unit_of("u", 4) == ("N",) * 4
    assert ex.servo.units == ("m",) * 4
    with pytest.raises(ValueError, match=r"argument 'units\['u'\]' must have 4 entries \(l, one per input\), got 3"):
        ex.model.replace(units={"q": ("m",) * 6, "u": ("N",) * 3}).dims(ex.q0)
    with pytest.raises(ValueError, match=r"argument 'units' has key\(s\) \['v'\]"):
        ex.model.replace(units={"v": ("m",)})
    with pytest.raises(TypeError, match="argument 'units' must be a dict"):
        ex.model.replace(units=("m",))


def test_plots_refuse_the_wrong_result_type():
    class R:
        metrics = {}
        def trajectory(self, i): ...

    with pytest.raises(TypeError, match="got a BatchResult; pass one of its kept tasks"):
        plot.plot_errors(R())
    with pytest.raises(TypeError, match="must be a jaxctc.BatchResult"):
        plot.plot_error_distribution(object())
