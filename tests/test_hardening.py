"""Issue 17 (evaluate / report / config half): validation gaps, scenario files, intervals,
reports written as a unit, strict JSON, cost-mode labels, plots named by the scenario."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from scipy import stats

import sc3env  # noqa: F401  (registers the env)
from evaluation import compare, report
from evaluation.compare import Args
from sc3env import ENV_ID, LoopConfig, Plant
from sc3env.action import action_to_allocation, as_action_array
from sc3env.scenario import Scenario, ScenarioWarning, load_plant

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "docs" / "examples"


def strict_json(text: str) -> object:
    """json.loads that refuses NaN/Infinity (which Python's json writes by default)."""

    def refuse(name: str) -> None:
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


# --------------------------------------------------------------------------------------
# Validation gaps (LoopConfig, actions)
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("distance_ul_m", 1e160),
        ("distance_dl_m", 1e160),
        ("carrier_hz", 1e300),
        ("carrier_hz", 10.0),
        ("cycle_s", True),
        ("rho", True),
        ("power_ul_w", False),
        ("n_state", True),
        ("log2_det_a", True),
    ],
)
def test_out_of_range_and_bool_fields_are_refused(field, value):
    with pytest.raises(ValueError, match=field):
        LoopConfig.paper(**{field: value})
    with pytest.raises(ValueError, match=field):
        gym.make(ENV_ID, **{field: value})


def test_extreme_but_accepted_values_give_finite_times():
    """At the edges of the accepted ranges path gains and the env's outputs stay finite."""
    env = gym.make(ENV_ID, distance_ul_m=1e8, carrier_hz=1e12, render_mode="ansi")
    env.reset(seed=0)
    _, reward, *_, info = env.step(env.action_space.sample())
    assert math.isfinite(reward)
    for key in ("time_ul_s", "time_dl_s", "task_bits", "lqr_cost"):
        assert np.all(np.isfinite(info[key])), key
    assert "nan" not in env.render().lower()


def test_numpy_scalars_are_numbers():
    loop = LoopConfig.paper(rho=np.float32(0.02), n_state=np.int64(10), cycle_s=np.float64(0.01))
    assert type(loop.rho) is float and loop.rho == pytest.approx(0.02, rel=1e-7)
    assert type(loop.n_state) is int and loop.n_state == 10
    json.dumps(loop.to_dict())  # numpy scalars would not serialize
    env = gym.make(ENV_ID, rho=np.float32(0.005))
    assert all(lp.rho == pytest.approx(0.005, rel=1e-6) for lp in env.unwrapped.loops)


@pytest.mark.parametrize(
    "bad",
    [
        {"a": 1},
        np.array([0.1, 0.2, 0.3, 0.4]) + 1j,
        ["0.1", "0.2", "0.3", "0.4"],
        np.array(["0.1", "0.2", "0.3", "0.4"]),
        [True, False, True, False],
        "0.1 0.2 0.3 0.4",
        None,
        [0.1, "x", 0.3, 0.4],
    ],
)
def test_actions_that_are_not_real_arrays_raise_value_error(bad):
    with pytest.raises(ValueError, match="action must"):
        as_action_array(bad)
    with pytest.raises(ValueError, match="action must"):
        action_to_allocation(bad, n_loops=2, bandwidth_hz=1e5)


def test_real_actions_still_map():
    a = as_action_array([0, 1, np.float32(0.5), 2])  # ints and numpy scalars are fine
    assert a.dtype == np.float64 and a.tolist() == [0.0, 1.0, 0.5, 2.0]
    out = action_to_allocation([0.0, 0.0, 0.0, 0.0], n_loops=2, bandwidth_hz=1e5)
    assert out["bandwidth_ul_hz"].sum() + out["bandwidth_dl_hz"].sum() == pytest.approx(1e5)


# --------------------------------------------------------------------------------------
# Scenario files, names, inherited fields, plants
# --------------------------------------------------------------------------------------
def test_yaml_reads_exponents_as_numbers(tmp_path):
    f = tmp_path / "cell.yaml"
    f.write_text(
        "preset: default\nbandwidth_hz: 2e5\ncpu_mode: shared\ncpu_hz: 3.0e5\nrho: 1e-3\n"
        "horizon: 12\nname: '1e3'\n"
    )
    s = Scenario.load(f)
    assert s.bandwidth_hz == 2e5 and s.cpu_hz == 3e5
    assert all(lp.rho == 1e-3 for lp in s.loops) and s.horizon == 12
    assert s.name == "1e3"  # quoted: still a string


def test_name_override_works_everywhere():
    assert Scenario.load("default", name="x").name == "x"
    assert Scenario.from_name("paper", name="y").name == "y"
    env = gym.make(ENV_ID, scenario="default", name="x")
    assert env.unwrapped.scenario.name == "x"
    assert Scenario.load(EXAMPLES / "factory.toml", name="z").name == "z"


def test_loop_table_without_plant_numbers_warns(tmp_path):
    f = tmp_path / "cell.toml"
    f.write_text("[[loops]]\nrho = 0.02\n\n[[loops]]\nn_state = 4\nlog2_det_a = 2.0\n")
    with pytest.warns(ScenarioWarning, match=r"cell\.toml: loops\[0\] gives no n_state or log2"):
        s = Scenario.load(f)
    # The inherited values are the paper's, as the warning says (not the preset's loops).
    paper = LoopConfig.paper()
    assert (s.loops[0].n_state, s.loops[0].log2_det_a) == (paper.n_state, paper.log2_det_a)
    assert s.loops[0].distance_ul_m == paper.distance_ul_m and s.loops[1].n_state == 4
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        f.write_text("[[loops]]\nn_state = 4\nlog2_det_a = 2.0\n")
        Scenario.load(f)  # complete tables: no warning


def test_example_files_load_without_warnings():
    files = sorted(EXAMPLES.glob("*.toml")) + sorted(EXAMPLES.glob("*.yaml"))
    assert {f.name for f in files} >= {"factory.toml", "factory.yaml", "dense_rician.toml"}
    with warnings.catch_warnings():
        warnings.simplefilter("error", ScenarioWarning)
        scenarios = {f.name: Scenario.load(f) for f in files}
    toml, yaml = scenarios["factory.toml"], scenarios["factory.yaml"]
    assert toml.cpu_shared and yaml.cpu_shared and toml.name == "factory"
    # The same cell in both formats, except the third loop (a plant given inline in YAML).
    assert toml.loops[:2] == yaml.loops[:2]
    assert toml.bandwidth_hz == yaml.bandwidth_hz == 300e3
    for s in scenarios.values():
        env = gym.make(ENV_ID, scenario=s)
        env.reset(seed=0)
        assert math.isfinite(env.step(env.action_space.sample())[1])


def test_plant_from_file_matches_the_plant():
    """A loop's plant file gives the numbers sc3env.Plant derives from the same matrices."""
    s = Scenario.load(EXAMPLES / "factory.toml")
    a = np.array([[4.0, 0.2, 0.0], [0.0, 2.0, 0.1], [0.0, 0.0, 1.5]])
    eye = np.eye(3)
    plant = Plant(a, eye, eye, np.zeros((3, 3)), 0.01 * eye)
    arm = s.loops[0]
    assert arm.n_state == 3
    assert arm.log2_det_a == pytest.approx(math.log2(4.0 * 2.0 * 1.5), rel=1e-12)
    assert arm.lqr_scale == pytest.approx(plant.lqr_scale, rel=1e-9)
    assert arm.lqr_floor == pytest.approx(plant.lqr_floor, rel=1e-9)


def _load_fails(path, text: str, match: str) -> None:
    """Writing ``text`` to ``path`` makes :meth:`Scenario.load` fail with ``match``."""
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        Scenario.load(path)


def test_plant_npz_and_disagreeing_numbers(tmp_path):
    a = np.array([[1.5, 0.0], [0.0, 3.0]])
    np.savez(
        tmp_path / "p.npz", A=a, B=np.eye(2), Q=np.eye(2), R=np.zeros((2, 2)), Sigma_v=np.eye(2)
    )
    plant = load_plant("p.npz", tmp_path)
    assert plant.log2_det_a == pytest.approx(math.log2(4.5))
    f = tmp_path / "c.toml"
    text = '[[loops]]\nplant = "p.npz"\nn_state = 3\n'
    _load_fails(f, text, r"c\.toml: loops\[0\]: n_state=3 disagrees")
    text = '[[loops]]\nplant = "missing.npz"\n'
    _load_fails(f, text, r"c\.toml: loops\[0\]: plant file .*missing\.npz")
    text = "[[loops]]\nplant = {A = [[2.0]], B = [[1.0]], Q = [[1.0]], R = [[0.0]]}\n"
    _load_fails(f, text, "missing matrices")


def test_file_errors_name_the_file_the_loop_and_the_field(tmp_path):
    f = tmp_path / "bad.toml"
    text = (
        "[[loops]]\nn_state = 4\nlog2_det_a = 2.0\n\n"
        "[[loops]]\nn_state = 4\nlog2_det_a = 2.0\nrho = 2.0\n"
    )
    _load_fails(f, text, r"bad\.toml: loops\[1\]: rho must be")
    text = "rho = [0.01, 0.01, 5.0, 0.01]\n"
    _load_fails(f, text, r"bad\.toml: per-loop field, loops\[2\]: rho must be")
    _load_fails(f, "rho = = 1\n", r"bad\.toml: not valid TOML")
    _load_fails(tmp_path / "bad.yaml", "a: [1, 2\n", r"bad\.yaml: not valid YAML")


# --------------------------------------------------------------------------------------
# Statistics: intervals of positive quantities
# --------------------------------------------------------------------------------------
def test_positive_interval_stays_positive_with_few_seeds():
    x = [0.4, 0.6, 9.0]  # mean 3.33, t-interval 3.33 +- 12: reaches far below zero
    m, h = report.mean_ci(x)
    assert m - h < 0
    m2, lo, hi = report.positive_ci(x)
    assert m2 == pytest.approx(m) and 0 < lo < m < hi


def test_positive_interval_is_the_delta_method_log_interval():
    """Agrees with the t-interval to first order when the spread is small, and is the
    interval exp(log m -+ t se/m) (an independent evaluation of the same formula)."""
    rng = np.random.default_rng(0)
    x = 10.0 + 0.01 * rng.standard_normal(50)
    m, lo, hi = report.positive_ci(x)
    _, h = report.mean_ci(x)
    assert lo == pytest.approx(m - h, rel=1e-6) and hi == pytest.approx(m + h, rel=1e-6)
    y = np.array([1.0, 2.0, 4.0, 8.0])
    se = y.std(ddof=1) / 2.0
    t = stats.t.ppf(0.975, 3)
    m, lo, hi = report.positive_ci(y)
    assert math.log(hi) - math.log(m) == pytest.approx(t * se / m)
    assert math.log(m) - math.log(lo) == pytest.approx(t * se / m)
    assert report.positive_ci([0.0, 0.0]) == (0.0, 0.0, 0.0)
    assert math.isnan(report.positive_ci([1.0])[1])


def test_dumps_json_is_strict():
    text = report.dumps_json({"a": math.nan, "b": [1.0, math.inf], "c": np.float32(2.5)})
    assert strict_json(text) == {"a": None, "b": [1.0, None], "c": 2.5}


# --------------------------------------------------------------------------------------
# compare: arguments, units of output, labels
# --------------------------------------------------------------------------------------
def small(out: Path, **kw) -> Args:
    base = {
        "out": out,
        "scenarios": ("default",),
        "seeds": (0,),
        "schemes": ("JointOptimal", "EqualShare"),
        "steps": 3,
        "workers": 1,
        "progress": False,
    }
    return Args(**(base | kw))


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--seeds", "-1"], "seeds must be integers >= 0"),
        (["--steps", "-5"], "steps must be >= 1"),
        (["--n-seeds", "0"], "--n-seeds must be >= 1"),
        (["--n-seeds", "2", "--seed0", "-3"], "--seed0 must be >= 0"),
        (["--workers", "0"], "workers must be >= 1"),
        (["--schemes"], "give at least one scheme or agent"),
        (["--set", "rho=0.1", "--set", "rho=0.2"], "gives a key twice"),
        (["--sweep", "rho=0.1,0.2", "--set", "rho=0.1"], "clash"),
        (["--cost-mode", "dynamic", "--set", "cost_mode=stationary"], "cost mode once"),
        (["--set", "rho=nan"], "must be finite"),
        (["--cost-mode", "bogus"], "invalid choice"),
    ],
)
def test_compare_arguments_are_validated_up_front(argv, match, capsys):
    with pytest.raises(SystemExit) as exc:
        compare.parse_args(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert match in err and len(err.splitlines()) == 1, err


def test_cost_mode_simulated_flag_and_labels(tmp_path):
    args = compare.parse_args(["--cost-mode", "simulated", "--out", str(tmp_path)])
    assert args.cost_mode == "simulated"
    outcome = compare.run(small(tmp_path / "sim", cost_mode="simulated", plots=False))
    assert {r["cost_mode"] for r in outcome.rows} == {"simulated"}
    text = (tmp_path / "sim" / "summary.md").read_text()
    assert "cost mode `simulated`" in text and "stand-in" in text
    assert "Warning: only 1 seed" in text


def test_every_report_names_its_cost_mode(tmp_path):
    compare.run(small(tmp_path / "dyn", cost_mode="dynamic", plots=False))
    text = (tmp_path / "dyn" / "summary.md").read_text()
    assert "cost mode `dynamic`" in text and "myopic" in text
    compare.run(small(tmp_path / "st", plots=False, seeds=tuple(range(5))))
    text = (tmp_path / "st" / "summary.md").read_text()
    assert "cost mode `stationary`" in text and "stand-in" not in text
    assert "Warning: only" not in text  # 5 seeds: no warning


def test_nan_never_reaches_the_json(tmp_path, monkeypatch):
    """A non-finite number in a row is written as null, never as bare NaN."""
    from evaluation import backends

    real = backends.run_job

    def with_nan(job):
        res = real(job)
        res.row["p95_cycle_excess_cost"] = math.nan
        res.per_loop["excess_cost"][0] = math.inf
        return res

    monkeypatch.setattr(backends, "run_job", with_nan)
    compare.run(small(tmp_path / "o", plots=False))
    data = strict_json((tmp_path / "o" / "results.json").read_text())
    assert data["rows"][0]["p95_cycle_excess_cost"] is None
    strict_json((tmp_path / "o" / "config.json").read_text())


def test_report_is_written_as_a_unit(tmp_path, monkeypatch):
    out = tmp_path / "cmp"
    compare.run(small(out, seeds=(0, 1)))
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert any(n.endswith(".png") for n in before)
    (out / "my_notes.txt").write_text("keep me")  # not the report's: never touched

    def killed(*a, **k):
        raise KeyboardInterrupt  # stands for a kill in the middle of the report phase

    monkeypatch.setattr(report, "write_summary", killed)
    with pytest.raises(KeyboardInterrupt):
        compare.run(small(out, seeds=(2, 3)))
    after = {p.name: p.read_bytes() for p in out.iterdir() if p.name != "my_notes.txt"}
    assert after == before  # the old report, whole: no new results beside the old summary
    assert not list(tmp_path.glob(".cmp.partial-*"))  # the staging folder is gone
    monkeypatch.undo()
    # A --no-plots rerun leaves no stale PNGs (and keeps the foreign file).
    compare.run(small(out, seeds=(2, 3), plots=False))
    assert not list(out.glob("*.png"))
    assert (out / "my_notes.txt").read_text() == "keep me"
    assert "seeds (2, 3)" in (out / "summary.md").read_text()


def test_report_replaces_a_folder_of_its_own_files(tmp_path):
    out = tmp_path / "cmp"
    compare.run(small(out))
    inode = out.stat().st_ino
    compare.run(small(out, plots=False))
    assert out.stat().st_ino != inode  # swapped in as a whole folder
    assert not list(out.glob("*.png"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cmp"]


def test_plots_are_named_by_the_scenario_name_and_show_a_shared_cpu(tmp_path, monkeypatch):
    import matplotlib.figure

    shapes: dict[str, tuple[int, int]] = {}
    real = matplotlib.figure.Figure.savefig

    def record(fig, path, **kw):
        title = fig._suptitle.get_text() if fig._suptitle is not None else fig.axes[0].title
        shapes[Path(path).name] = (len(fig.axes), str(title))
        return real(fig, path, **kw)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", record)
    scen = str(EXAMPLES / "factory.toml")
    compare.run(small(tmp_path / "o", scenarios=(scen,), overrides=(("horizon", 5),)))
    names = {p.name for p in (tmp_path / "o").glob("*.png")}
    assert names == {"cost_by_scheme_factory.png", "cdf_cost_factory.png", "allocation_factory.png"}
    n_axes, title = shapes["allocation_factory.png"]
    assert n_axes == 2 * 2 and "factory" in title and "shared CPU" in title  # bandwidth + CPU
    assert "factory" in shapes["cost_by_scheme_factory.png"][1]
    assert "## `factory` (`" in (tmp_path / "o" / "summary.md").read_text()
    # --set name=... relabels the files too; the per-loop CPU preset has one column.
    compare.run(small(tmp_path / "p", overrides=(("name", "mine"),)))
    assert (tmp_path / "p" / "allocation_mine.png").exists()
    assert shapes["allocation_mine.png"][0] == 2


@pytest.mark.parametrize("bad", [[0j] * 8, ["0.5"] * 8, {"share": 0.0}, None, [True] * 8], ids=str)
def test_env_step_refuses_non_real_actions(bad: object) -> None:
    """The env's own step (single and vector) refuses complex, numeric-string, dict, None and
    boolean actions with ValueError instead of silently casting them."""
    env = gym.make(ENV_ID).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(bad)
    vec = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point")
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        vec.step([bad, bad] if bad is not None else None)
