"""Scenarios (sc3env/scenario.py): presets, validation, files, overrides; the default's design."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sc3env  # noqa: F401  (registers the env)
from sc3env import ENV_ID
from sc3env.config import LoopConfig
from sc3env.scenario import (
    COST_MODES,
    LOOP_FIELDS,
    PRESETS,
    Scenario,
    ScenarioWarning,
    register_cost_mode,
)


def test_presets() -> None:
    assert set(PRESETS) >= {"paper", "default", "dense"}
    paper = Scenario.from_name("paper")
    assert paper.loops == (LoopConfig.paper(),)
    assert (paper.fading, paper.shadowing_std_db, paper.mobility) == ("none", 0.0, False)
    assert paper.bandwidth_hz == 1e6
    default = Scenario.from_name("default")
    assert default.n_loops == 4
    # Heterogeneous: distinct intrinsic rates per state, state sizes, rho, alpha, cycles.
    for field in ("n_state", "rho", "alpha_cycles_per_bit", "cycle_s", "distance_ul_m"):
        assert len({getattr(lp, field) for lp in default.loops}) >= 3, field
    assert len({lp.log2_det_a / lp.n_state for lp in default.loops}) >= 3
    d = np.array([[lp.distance_ul_m, lp.distance_dl_m] for lp in default.loops])
    assert d.min() >= 100 and d.max() <= 1000
    assert (default.fading, default.shadowing_std_db, default.duplex) == ("rayleigh", 8.0, "fdd")
    assert 1.0 <= default.speed_m_per_s <= 3.0
    assert default.horizon == 200 and default.unstable_penalty == 100.0
    dense = Scenario.from_name("dense")
    assert dense.n_loops >= 16
    assert dense.bandwidth_hz == pytest.approx(default.bandwidth_hz * dense.n_loops / 4)


def test_effective_loops_take_the_cells_resources() -> None:
    s = Scenario.from_name("default", cpu_mode="shared", cpu_hz=5e9)
    assert all(lp.bandwidth_hz == s.bandwidth_hz for lp in s.effective_loops)
    assert all(lp.cpu_hz == 5e9 for lp in s.effective_loops)
    # The loops themselves keep their own CPUs (nothing goes stale on a later change).
    back = s.replace(cpu_mode="per_loop")
    assert [lp.cpu_hz for lp in back.effective_loops] == [lp.cpu_hz for lp in back.loops]
    assert back.loops[0].cpu_hz == 2e9


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("bandwidth_hz", -1.0, r"bandwidth_hz must be a number in \[1.0, "),
        ("bandwidth_hz", float("nan"), "bandwidth_hz"),
        ("cpu_mode", "pooled", r"cpu_mode must be one of \['per_loop', 'shared'\]"),
        ("cpu_hz", 0.0, "cpu_hz"),
        ("path_loss_model", "umi", "path_loss_model must be one of"),
        ("shadowing_std_db", 40.0, r"shadowing_std_db must be a number in \[0.0, 30.0\]"),
        ("fading", "nakagami", "fading must be one of"),
        ("rician_k_db", 100.0, "rician_k_db"),
        ("speed_m_per_s", -1.0, "speed_m_per_s"),
        ("duplex", "half", "duplex"),
        ("fading_block_cycles", 0, r"fading_block_cycles must be an integer in \[1"),
        ("fading_block_cycles", 1.5, "fading_block_cycles"),
        ("mobility", "yes", "mobility must be True or False"),
        ("mobility_model", "levy", "mobility_model"),
        ("horizon", 0, r"horizon must be an integer in \[1"),
        ("horizon", True, "horizon"),
        ("cost_mode", "quadratic", "cost_mode must be one of"),
        ("unstable_penalty", 0.0, "unstable_penalty"),
        ("csi_delay", 17, r"csi_delay must be an integer in \[0, 16\]"),
        ("csi_noise_std_db", -1.0, "csi_noise_std_db"),
        ("time_control", "free", "time_control"),
        ("n_loops", 0, r"n_loops must be an integer in \[1, 1024\]"),
        ("rho", 1.5, "rho must be in the open interval"),
        ("rho", [0.1, 0.2], "rho must be a scalar or a sequence of n_loops=4"),
        ("n_state", 0, "n_state"),
        ("loop_cpu_hz", -5.0, "cpu_hz"),
        ("colour", "red", "unknown scenario field"),
    ],
)
def test_validation_names_the_field(field: str, value: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Scenario.from_name("default", **{field: value})


def test_mobility_distances_inside_the_disc() -> None:
    with pytest.raises(ValueError, match="distance_ul_m must lie in"):
        Scenario.from_name("default", mobility=True, cell_radius_m=500.0)
    Scenario.from_name("default", mobility=True)  # the default's distances fit


def test_overrides_scalar_and_per_loop() -> None:
    s = Scenario.from_name("default", rho=0.03, distance_ul_m=[100, 200, 300, 400])
    assert [lp.rho for lp in s.loops] == [0.03] * 4
    assert [lp.distance_ul_m for lp in s.loops] == [100, 200, 300, 400]
    s = Scenario.from_name("default", loop_cpu_hz=3e9, horizon=50, fading="rician")
    assert all(lp.cpu_hz == 3e9 for lp in s.loops)
    assert (s.horizon, s.fading) == (50, "rician")
    assert set(LOOP_FIELDS) <= {f for f in LoopConfig.__dataclass_fields__}


def test_n_loops_cycles_templates_deterministically() -> None:
    base = Scenario.from_name("default")
    s = Scenario.from_name("default", n_loops=10)
    assert s.n_loops == 10
    assert s.bandwidth_hz == pytest.approx(base.bandwidth_hz * 10 / 4)
    for k, lp in enumerate(s.loops):
        t = base.loops[k % 4]
        assert (lp.n_state, lp.rho, lp.cycle_s) == (t.n_state, t.rho, t.cycle_s)
    assert s.loops[4].distance_ul_m == pytest.approx(0.7 * base.loops[0].distance_ul_m)
    assert s == Scenario.from_name("default", n_loops=10)
    small = Scenario.from_name("default", n_loops=2)
    assert small.loops == tuple(
        lp.replace(bandwidth_hz=small.bandwidth_hz) for lp in base.loops[:2]
    )
    # An explicit bandwidth is kept as given.
    assert Scenario.from_name("default", n_loops=8, bandwidth_hz=1e5).bandwidth_hz == 1e5


def test_bandwidth_has_one_home(tmp_path) -> None:
    # A loop's bandwidth is the cell's B_max: a disagreeing loop value is refused, naming both.
    with pytest.raises(
        ValueError,
        match=r"loops\[0\]\.bandwidth_hz = 1000000\.0 Hz .* cell's bandwidth_hz = 200000\.0",
    ):
        Scenario(loops=(LoopConfig(bandwidth_hz=1e6),), bandwidth_hz=2e5)
    assert Scenario(loops=(LoopConfig(bandwidth_hz=2e5),), bandwidth_hz=2e5).bandwidth_hz == 2e5
    # Every way of building one keeps the loops on the cell's value.
    for s in (
        Scenario.from_name("dense"),
        Scenario.from_name("vehicular"),
        Scenario.from_name("default", bandwidth_hz=3e4, n_loops=6),
        Scenario.from_name(
            "paper", loops=[{"rho": 0.02, "n_state": 10, "log2_det_a": 5.0}], bandwidth_hz=5e5
        ),
    ):
        assert {lp.bandwidth_hz for lp in s.loops} == {s.bandwidth_hz}
        assert s.effective_loops[0].bandwidth_hz == s.bandwidth_hz
    with pytest.raises(ValueError, match=r"loops\[0\]\.bandwidth_hz"):
        Scenario.from_name("default").replace(loops=[LoopConfig(bandwidth_hz=1e6)])
    f = tmp_path / "cell.toml"
    f.write_text("bandwidth_hz = 3e5\n[[loops]]\nrho = 0.02\nn_state = 10\nlog2_det_a = 5.0\n")
    assert Scenario.load(f).loops[0].bandwidth_hz == 3e5
    f.write_text(
        "bandwidth_hz = 3e5\n[[loops]]\nbandwidth_hz = 1e6\nn_state = 10\nlog2_det_a = 5.0\n"
    )
    with pytest.raises(ValueError, match=r"cell\.toml.*bandwidth_hz = 1000000\.0 Hz disagrees"):
        Scenario.load(f)


def test_loops_from_dicts_and_objects() -> None:
    with pytest.warns(ScenarioWarning, match=r"loops\[0\] gives no n_state or log2_det_a"):
        s = Scenario.from_name("paper", loops=[{"rho": 0.02}, LoopConfig.paper(n_state=10)])
    assert s.n_loops == 2 and s.loops[0].rho == 0.02 and s.loops[1].n_state == 10
    with pytest.raises(ValueError, match="loops"):
        Scenario(loops=())


def test_toml_and_yaml_files(tmp_path) -> None:
    toml = tmp_path / "cell.toml"
    toml.write_text(
        'preset = "default"\nn_loops = 8\nfading = "rician"\nhorizon = 64\n'
        "rho = [0.005, 0.002, 0.02, 0.01, 0.005, 0.002, 0.02, 0.01]\n"
    )
    s = Scenario.from_file(toml)
    assert (s.n_loops, s.fading, s.horizon, s.name) == (8, "rician", 64, "cell")
    assert s.loops[2].rho == 0.02
    assert Scenario.load(str(toml), horizon=10).horizon == 10  # kwargs override the file
    yaml = tmp_path / "cell.yaml"
    yaml.write_text(
        "preset: paper\nbandwidth_hz: 2.0e+6\nloops:\n  - {distance_ul_m: 500.0}\n"
        "  - {rho: 0.05, n_state: 20, log2_det_a: 10.0}\n"
    )
    with pytest.warns(ScenarioWarning, match=r"cell\.yaml: loops\[0\]"):  # only loop 0
        s = Scenario.load(yaml)
    assert s.n_loops == 2 and s.bandwidth_hz == 2e6 and s.loops[1].rho == 0.05
    bad = tmp_path / "bad.toml"
    bad.write_text('fading = "fast"\n')
    with pytest.raises(ValueError, match="fading must be one of"):
        Scenario.from_file(bad)
    with pytest.raises(ValueError, match=r"\.toml, \.yaml"):
        Scenario.from_file(tmp_path / "cell.json")
    with pytest.raises(ValueError, match="scenario must be one of"):
        Scenario.load("nosuchpreset")


def test_register_cost_mode() -> None:
    register_cost_mode("test_mode", "sc3env.env:StationaryCost")
    try:
        assert Scenario.from_name("default", cost_mode="test_mode").cost_mode == "test_mode"
    finally:
        del COST_MODES["test_mode"]
    with pytest.raises(ValueError, match="module:Class"):
        register_cost_mode("x", "nocolon")


def test_to_dict_round_trip() -> None:
    s = Scenario.from_name("default")
    d = s.to_dict()
    loops = d.pop("loops")
    assert Scenario(loops=tuple(LoopConfig(**lp) for lp in loops), **d) == s


def test_default_scenario_allocation_matters() -> None:
    """The default's design targets, measured in the env: the joint optimum (all 2K
    bandwidths, closed-form times) beats the equal split of all 2K links by far, keeps
    every loop stable nearly always, and its excess costs are O(0.1-10)."""
    joint = pytest.importorskip("baselines.joint")
    env = gym.make(ENV_ID)
    u = env.unwrapped
    k, horizon, bw = u.n_loops, u.scenario.horizon, u.scenario.bandwidth_hz
    penalty = u.scenario.unstable_penalty * np.array([lp.lqr_scale for lp in u.loops])
    equal = u.allocation_to_action(np.full(k, bw / (2 * k)), np.full(k, bw / (2 * k)))
    ex_joint, ex_equal, stable_joint = [], [], []
    for seed in (1, 2, 3):
        env.reset(seed=seed)
        gains = []
        for _ in range(horizon):  # channels do not depend on actions: record them first
            gains.append((u.current_gain_ul, u.current_gain_dl))
            env.step(equal)
        g_u, g_d = (np.array(x) for x in zip(*gains, strict=True))
        prob = joint.JointProblem.from_loops(
            u.loops, bandwidth_hz=bw, gain_ul=g_u, gain_dl=g_d, penalty=penalty
        )
        sol = joint.solve_joint(prob)
        actions = u.allocation_to_action(sol.bandwidth_ul_hz, sol.bandwidth_dl_hz)
        for acts, out in ((actions, ex_joint), (None, ex_equal)):
            env.reset(seed=seed)
            for t in range(horizon):
                info = env.step(equal if acts is None else acts[t])[4]
                out.append(info["excess_cost"])
                if acts is not None:
                    stable_joint.append(info["stable"])
    ex_joint, ex_equal = np.array(ex_joint), np.array(ex_equal)
    gap = 1.0 - ex_joint.sum(1).mean() / ex_equal.sum(1).mean()
    assert gap >= 0.10
    assert np.mean(stable_joint) > 0.99
    per_loop = ex_joint.mean(0)
    assert np.all(per_loop > 0.05) and np.all(per_loop < 10.0)


def test_loop_array_cache_returns_fresh_correct_arrays():
    """``loop_array`` remembers arrays per loop tuple (a speed path): every call must still
    return a new array with the tuple's own values, whatever a caller did to an earlier one."""
    from sc3env.config import loop_array

    loops = (LoopConfig(), LoopConfig(rho=0.3), LoopConfig(rho=0.7))
    first = loop_array(loops, "rho")
    np.testing.assert_array_equal(first, [lp.rho for lp in loops])
    first[:] = -1.0  # a caller mutating its copy must not reach the cache
    np.testing.assert_array_equal(loop_array(loops, "rho"), [lp.rho for lp in loops])
    assert loop_array(loops, "rho") is not loop_array(loops, "rho")
    # Another tuple (equal or not) gets its own values; lists bypass the cache.
    other = (LoopConfig(rho=0.1), *loops[1:])
    np.testing.assert_array_equal(loop_array(other, "rho"), [0.1, 0.3, 0.7])
    np.testing.assert_array_equal(loop_array(list(loops), "cycle_s"), [lp.cycle_s for lp in loops])
