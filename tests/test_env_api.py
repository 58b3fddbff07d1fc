"""MultiLoopEnv: Gymnasium/SB3 API, the step against the model's reference functions,
cost modes, options, rendering (sc3env/env.py)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import sc3env
from sc3env import ENV_ID, LoopConfig, optimal_allocation_for_bandwidth
from sc3env.action import action_to_allocation
from sc3env.control import dynamic_entropy_step, excess_cost
from sc3env.cycle import cycle_bits, optimal_times
from sc3env.env import INFO_KEYS, CostModel, StationaryCost
from sc3env.link import rate_bps
from sc3env.scenario import COST_MODES, register_cost_mode


def _checked(**kw) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make(ENV_ID, **kw)
        check_env(env.unwrapped)
        sb3_check_env(gym.make(ENV_ID, **kw).unwrapped, warn=True)


@pytest.mark.parametrize("cost_mode", ["stationary", "dynamic"])
@pytest.mark.parametrize("fading", ["none", "rayleigh", "rician"])
@pytest.mark.parametrize("k", [1, 2, 4, 8, 16])
def test_check_env_zero_warnings(k: int, fading: str, cost_mode: str) -> None:
    _checked(n_loops=k, fading=fading, cost_mode=cost_mode)


@pytest.mark.parametrize(
    "kw",
    [
        {"scenario": "paper"},
        {"scenario": "dense"},
        {"time_control": "action"},
        {"cpu_mode": "shared", "n_loops": 3},
        {"cpu_mode": "shared", "time_control": "action", "cost_mode": "dynamic"},
        {"mobility": True, "duplex": "tdd", "path_loss_model": "uma"},
        {"csi_delay": 1, "csi_noise_std_db": 3.0, "fading_block_cycles": 3},
        {"mobility": True, "mobility_model": "random_waypoint", "speed_m_per_s": 20.0},
    ],
)
def test_check_env_other_configurations(kw: dict) -> None:
    _checked(**kw)


def test_registration_and_spaces() -> None:
    spec = gym.spec(ENV_ID)
    assert spec.max_episode_steps is None
    assert spec.vector_entry_point == "sc3env.vector:MultiLoopVectorEnv"
    env = gym.make(ENV_ID)
    u = env.unwrapped
    assert isinstance(u, sc3env.MultiLoopEnv)
    assert env.action_space == gym.spaces.Box(-1, 1, (8,), np.float32)
    assert env.observation_space == gym.spaces.Box(-1, 1, (36,), np.float32)
    assert u.metadata["render_modes"] == ["ansi", "rgb_array"]
    assert u.loops == u.scenario.effective_loops and len(u.loops) == 4
    assert gym.make(ENV_ID, cost_mode="dynamic").observation_space.shape == (40,)
    assert gym.make(ENV_ID, cpu_mode="shared").action_space.shape == (12,)
    assert gym.make(ENV_ID, time_control="action").action_space.shape == (20,)
    # The public names, in ruff's isort-style order (constants first), all importable.
    assert "MultiLoopEnv" in sc3env.__all__ and sc3env.ENV_ID == ENV_ID
    assert all(hasattr(sc3env, name) for name in sc3env.__all__)


def _reference_cycle(u, action, gain_ul, gain_dl):
    """The model's reference functions for one cycle of the closed-form, per-loop-CPU env."""
    loops = u.loops
    arr = {f: np.array([getattr(lp, f) for lp in loops], dtype=float) for f in (
        "rho", "alpha_cycles_per_bit", "cycle_s", "cpu_hz", "n_state", "log2_det_a",
        "lqr_scale", "lqr_floor", "power_ul_w", "power_dl_w", "noise_w_per_hz",
    )}  # fmt: skip
    alloc = action_to_allocation(action, n_loops=len(loops), bandwidth_hz=u.scenario.bandwidth_hz)
    c_u = arr["power_ul_w"] * gain_ul / arr["noise_w_per_hz"]
    c_d = arr["power_dl_w"] * gain_dl / arr["noise_w_per_hz"]
    t_u, t_c, t_d, d = optimal_times(
        rate_bps(alloc["bandwidth_ul_hz"], c_u),
        rate_bps(alloc["bandwidth_dl_hz"], c_d),
        arr["cpu_hz"],
        arr["rho"],
        arr["alpha_cycles_per_bit"],
        arr["cycle_s"],
    )
    penalty = u.scenario.unstable_penalty * arr["lqr_scale"]
    with np.errstate(divide="ignore"):
        e = np.minimum(excess_cost(d, arr["n_state"], arr["log2_det_a"], arr["lqr_scale"]), penalty)
    return alloc, t_u, t_c, t_d, d, e, arr


@pytest.mark.parametrize("scenario", ["default", "dense"])
def test_step_matches_reference_functions(scenario: str) -> None:
    env = gym.make(ENV_ID, scenario=scenario)
    u = env.unwrapped
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(40):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        g_u, g_d = u.current_gain_ul, u.current_gain_dl
        _, reward, terminated, _, info = env.step(a)
        assert set(INFO_KEYS) <= set(info) and all(info[k].shape == (u.n_loops,) for k in INFO_KEYS)
        alloc, t_u, t_c, t_d, d, e, arr = _reference_cycle(u, a, g_u, g_d)
        np.testing.assert_array_equal(info["gain_ul"], g_u)
        np.testing.assert_array_equal(info["gain_dl"], g_d)
        np.testing.assert_array_equal(info["bandwidth_ul_hz"], alloc["bandwidth_ul_hz"])
        np.testing.assert_array_equal(info["bandwidth_dl_hz"], alloc["bandwidth_dl_hz"])
        np.testing.assert_array_equal(info["cpu_hz"], arr["cpu_hz"])
        for key, ref in (("time_ul_s", t_u), ("time_comp_s", t_c), ("time_dl_s", t_d)):
            np.testing.assert_allclose(info[key], ref, rtol=1e-12, err_msg=key)
        np.testing.assert_allclose(info["task_bits"], d, rtol=1e-12)
        np.testing.assert_allclose(info["bits_ul"], d / arr["rho"], rtol=1e-12)
        np.testing.assert_allclose(info["bits_dl"], d, rtol=1e-12)
        np.testing.assert_allclose(info["excess_cost"], e, rtol=1e-10)
        np.testing.assert_allclose(info["lqr_cost"], info["excess_cost"] + arr["lqr_floor"])
        np.testing.assert_array_equal(info["stable"], info["task_bits"] > arr["log2_det_a"])
        assert reward == pytest.approx(-np.mean(info["excess_cost"]), rel=1e-12)
        assert terminated is False and isinstance(reward, float)
        np.testing.assert_allclose(
            info["time_ul_s"] + info["time_comp_s"] + info["time_dl_s"], arr["cycle_s"]
        )


def test_paper_preset_reproduces_the_model() -> None:
    """Single loop, static channel, the (P3)-optimal shares: the foundations' numbers."""
    loop = LoopConfig.paper()
    try:
        from baselines.p3 import solve_p3

        sol = solve_p3(loop.snr_coef_ul_hz, loop.snr_coef_dl_hz, loop.rho, loop.bandwidth_hz)
        b_u = float(sol.bandwidth_ul_hz)
    except ImportError:  # pragma: no cover - fallback: minimize (P3) with scipy
        from scipy.optimize import minimize_scalar

        def p3(x: float) -> float:
            ru = rate_bps(x * 1e6, loop.snr_coef_ul_hz)
            return 1 / (loop.rho * ru) + 1 / rate_bps((1 - x) * 1e6, loop.snr_coef_dl_hz)

        b_u = minimize_scalar(p3, bounds=(0.5, 0.999), method="bounded").x * 1e6
    b_d = loop.bandwidth_hz - b_u
    assert 0.90 < b_u / loop.bandwidth_hz < 0.94
    env = gym.make(ENV_ID, scenario="paper")
    u = env.unwrapped
    assert u.loops == (loop,)
    env.reset(seed=0)
    np.testing.assert_allclose(u.current_gain_ul, loop.gain_ul, rtol=1e-13)
    action = u.allocation_to_action(np.array([b_u]), np.array([b_d]))
    ref = optimal_allocation_for_bandwidth(loop, b_u, b_d)
    for _ in range(3):  # static channel: every cycle the same
        info = env.step(action)[4]
        for key in ("task_bits", "lqr_cost"):
            assert info[key][0] == pytest.approx(getattr(ref, key), rel=1e-9), key
        assert info["bandwidth_ul_hz"][0] == pytest.approx(b_u, rel=1e-6)
        exact = optimal_allocation_for_bandwidth(
            loop, info["bandwidth_ul_hz"][0], info["bandwidth_dl_hz"][0]
        )
        for key in ("task_bits", "lqr_cost", "time_ul_s", "time_comp_s", "time_dl_s"):
            assert info[key][0] == pytest.approx(getattr(exact, key), rel=1e-12), key
    assert ref.task_bits == pytest.approx(1012, abs=1)


def test_unstable_loop_costs_the_penalty() -> None:
    env = gym.make(ENV_ID)
    u = env.unwrapped
    env.reset(seed=1)
    k = u.n_loops
    b = np.full(k, 40e3)
    b[0] = 1e-3  # loop 0 starved
    _, reward, _, _, info = env.step(u.allocation_to_action(b, b))
    scale = np.array([lp.lqr_scale for lp in u.loops])
    assert not info["stable"][0] and info["excess_cost"][0] == pytest.approx(100 * scale[0])
    assert info["lqr_cost"][0] == pytest.approx(100 * scale[0] + u.loops[0].lqr_floor)
    assert np.all(np.isfinite(info["excess_cost"])) and np.isfinite(reward)
    assert np.all(info["excess_cost"] <= 100 * scale * (1 + 1e-12))


def test_shared_cpu_and_action_times() -> None:
    env = gym.make(ENV_ID, cpu_mode="shared", time_control="action")
    u = env.unwrapped
    env.reset(seed=4)
    k, pool = u.n_loops, u.scenario.cpu_hz
    rng = np.random.default_rng(1)
    for _ in range(10):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        g_u, g_d = u.current_gain_ul, u.current_gain_dl
        info = env.step(a)[4]
        alloc = u.action_to_allocation(a)
        np.testing.assert_allclose(info["cpu_hz"], alloc["cpu_hz"], rtol=1e-14)
        assert info["cpu_hz"].sum() == pytest.approx(pool)
        lp = u.loops
        rho = np.array([x.rho for x in lp])
        alpha = np.array([x.alpha_cycles_per_bit for x in lp])
        n0 = np.array([x.noise_w_per_hz for x in lp])
        c_u = np.array([x.power_ul_w for x in lp]) * g_u / n0
        c_d = np.array([x.power_dl_w for x in lp]) * g_d / n0
        bits_ul, bits_dl, d = cycle_bits(
            alloc["bandwidth_ul_hz"],
            alloc["bandwidth_dl_hz"],
            alloc["time_ul_s"],
            alloc["time_comp_s"],
            alloc["time_dl_s"],
            alloc["cpu_hz"],
            c_u,
            c_d,
            rho,
            alpha,
        )
        np.testing.assert_allclose(info["task_bits"], d, rtol=1e-12)
        np.testing.assert_allclose(info["bits_ul"], bits_ul, rtol=1e-12)
        np.testing.assert_allclose(info["bits_dl"], bits_dl, rtol=1e-12)
        np.testing.assert_allclose(info["time_comp_s"], alloc["time_comp_s"], rtol=1e-14)
    # The compute slot caps what is processed: a tiny compute slot starves the loop.
    tf = np.tile([0.9, 1e-4, 0.0999], (k, 1))
    a = u.allocation_to_action(np.full(k, 1e4), np.full(k, 1e4), time_fractions=tf)
    info = env.step(a)[4]
    processed = info["time_comp_s"] * info["cpu_hz"] / alpha
    np.testing.assert_allclose(info["bits_ul"], processed, rtol=1e-12)
    with pytest.raises(ValueError, match="time_fractions"):
        u.allocation_to_action(np.ones(k), np.ones(k))


def test_shared_cpu_closed_form_matches_optimal_times() -> None:
    env = gym.make(ENV_ID, cpu_mode="shared")
    u = env.unwrapped
    env.reset(seed=5)
    f = np.array([1e9, 2e9, 0.5e9, 2.5e9])
    b = np.full(4, 25e3)
    a = u.allocation_to_action(b, b, cpu_hz=f)
    g_u, g_d = u.current_gain_ul, u.current_gain_dl
    info = env.step(a)[4]
    np.testing.assert_allclose(info["cpu_hz"], f, rtol=1e-6)
    for k, loop in enumerate(u.loops):
        ref = optimal_allocation_for_bandwidth(
            loop,
            info["bandwidth_ul_hz"][k],
            info["bandwidth_dl_hz"][k],
            cpu_hz=info["cpu_hz"][k],
            gain_ul=g_u[k],
            gain_dl=g_d[k],
        )
        assert info["task_bits"][k] == pytest.approx(ref.task_bits, rel=1e-12)


def test_dynamic_cost_recursion() -> None:
    env = gym.make(ENV_ID, scenario="paper", cost_mode="dynamic")
    u = env.unwrapped
    env.reset(seed=0)
    loop = u.loops[0]
    nv = loop.noise_entropy_power
    np.testing.assert_allclose(u.entropy_state, [nv])  # N_0 = N(v)
    obs = env.reset(seed=0)[0]
    assert obs[-1] == -1.0  # log(N/N(v)) = 0
    a = u.allocation_to_action(np.array([0.9246e6]), np.array([0.0754e6]))
    n_prev = u.entropy_state
    for _ in range(30):  # constant rate (static channel): converges to the paper's bound
        info = env.step(a)[4]
        n_next = dynamic_entropy_step(n_prev, info["task_bits"], loop.n_state, loop.log2_det_a, nv)
        np.testing.assert_allclose(u.entropy_state, n_next, rtol=1e-14)
        np.testing.assert_allclose(info["entropy_power"], n_next, rtol=1e-14)
        n_prev = u.entropy_state
    bound = excess_cost(info["task_bits"], loop.n_state, loop.log2_det_a, loop.lqr_scale)
    np.testing.assert_allclose(info["excess_cost"], bound, rtol=1e-9)
    # Outage: the entropy grows to the documented cap, which is flagged.
    starve = u.allocation_to_action(np.array([1.0]), np.array([1e6]))
    for _ in range(60):
        obs, _, _, _, info = env.step(starve)
    assert info["entropy_capped"][0] and not info["stable"][0]
    cap = (1 + u.scenario.unstable_penalty) * nv
    np.testing.assert_allclose(u.entropy_state, [cap])
    assert info["excess_cost"][0] == pytest.approx(u.scenario.unstable_penalty * loop.lqr_scale)
    assert obs[-1] == pytest.approx(1.0)


def test_episode_truncates_at_horizon_never_terminates() -> None:
    env = gym.make(ENV_ID, horizon=17)
    env.reset(seed=0)
    for t in range(17):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert terminated is False
        assert truncated is (t == 16)
    assert env.unwrapped.cycle == 17


def test_reset_options_override_one_episode() -> None:
    env = gym.make(ENV_ID, fading="none", shadowing_std_db=0.0)
    u = env.unwrapped
    env.reset(seed=0)
    static = u.current_gain_ul
    env.reset(seed=0, options={"fading": "rayleigh", "horizon": 5})
    assert u.scenario.fading == "rayleigh" and u.scenario.horizon == 5
    assert not np.allclose(u.current_gain_ul, static, rtol=1e-3, atol=0)
    env.reset(seed=0)
    assert u.scenario.fading == "none"
    np.testing.assert_array_equal(u.current_gain_ul, static)
    with pytest.raises(ValueError, match="may not change"):
        env.reset(options={"n_loops": 3})
    with pytest.raises(ValueError, match="may not change"):
        env.reset(options={"cost_mode": "dynamic"})
    with pytest.raises(ValueError, match="unknown scenario field"):
        env.reset(options={"speed": 3})


def test_observation_layout_and_csi_options() -> None:
    env = gym.make(ENV_ID)
    u = env.unwrapped
    obs, _ = env.reset(seed=2)
    k = u.n_loops
    g = np.concatenate([u.current_gain_ul, u.current_gain_dl])
    expect = np.clip((10 * np.log10(g) - u.gain_center_db) / 50.0, -1, 1).astype(np.float32)
    np.testing.assert_allclose(obs[: 2 * k], expect, atol=1e-6)
    loops = u.loops
    np.testing.assert_allclose(
        obs[2 * k : 3 * k], [lp.log2_det_a / lp.n_state for lp in loops], rtol=1e-6
    )
    np.testing.assert_allclose(
        obs[4 * k : 5 * k], [np.log10(lp.rho) / 4 for lp in loops], rtol=1e-6
    )
    # Delayed CSI: the observation shows the previous cycle's gains.
    env_d = gym.make(ENV_ID, csi_delay=1)
    env_d.reset(seed=2)
    prev = np.concatenate([env_d.unwrapped.current_gain_ul, env_d.unwrapped.current_gain_dl])
    obs_d = env_d.step(env_d.action_space.sample())[0]
    expect = np.clip((10 * np.log10(prev) - u.gain_center_db) / 50.0, -1, 1)
    np.testing.assert_allclose(obs_d[: 2 * k], expect, atol=1e-6)
    # Noisy CSI changes what is seen, not the true channel.
    env_n = gym.make(ENV_ID, csi_noise_std_db=4.0)
    obs_n = env_n.reset(seed=2)[0]
    np.testing.assert_array_equal(env_n.unwrapped.current_gain_ul, u.current_gain_ul)
    assert 0.5 < np.std((obs_n[: 2 * k] - obs[: 2 * k]) * 50.0) < 10.0


def test_bad_actions() -> None:
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    for bad in (np.nan, np.inf, -np.inf):
        a = np.zeros(8, dtype=np.float32)
        a[3] = bad
        with pytest.raises(ValueError, match="finite"):
            env.step(a)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(7, dtype=np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((1, 8), dtype=np.float32))
    a = np.array([3.0, -7, 0.2, 1.5, -2, 0, 9, -1], dtype=np.float32)
    env.reset(seed=0)
    info_a = env.step(a)[4]
    env.reset(seed=0)
    info_b = env.step(np.clip(a, -1, 1))[4]
    np.testing.assert_array_equal(info_a["bandwidth_ul_hz"], info_b["bandwidth_ul_hz"])


def test_render_modes() -> None:
    env = gym.make(ENV_ID, render_mode="ansi")
    env.reset(seed=0)
    assert "no step yet" in env.render()
    env.step(env.action_space.sample())
    text = env.render()
    assert "B_u kHz" in text and text.count("\n") >= 6
    env = gym.make(ENV_ID, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    with pytest.raises(ValueError, match="render_mode"):
        sc3env.MultiLoopEnv(render_mode="human")


class _ConstantCost(CostModel):
    """A plug-in cost model: excess = 1 for every loop-cycle (the seam's smallest use)."""

    def step(self, task_bits: np.ndarray) -> np.ndarray:
        self.info = {"plugin": np.ones_like(task_bits, dtype=bool)}
        return np.ones_like(task_bits)


def test_cost_model_seam() -> None:
    register_cost_mode("test_constant", f"{__name__}:_ConstantCost")
    try:
        env = gym.make(ENV_ID, cost_mode="test_constant")
        env.reset(seed=0)
        _, reward, _, _, info = env.step(env.action_space.sample())
        assert reward == -1.0 and info["plugin"].all()
    finally:
        del COST_MODES["test_constant"]
    assert issubclass(StationaryCost, CostModel)


def test_actions_not_mutated_and_any_array_like_accepted() -> None:
    env = gym.make(ENV_ID)
    a = np.array([3.0, -7, 0.25, 1.5, -2, 0, 0.5, -0.75], dtype=np.float32)  # float16-exact
    keep = a.copy()
    ref = None
    for action in (a, a.astype(np.float64), a.tolist(), a.astype(np.float16)):
        env.reset(seed=0)
        info = env.step(action)[4]
        np.testing.assert_array_equal(a, keep)
        if ref is None:
            ref = info
        for key in ("bandwidth_ul_hz", "task_bits", "excess_cost"):
            np.testing.assert_array_equal(info[key], ref[key], err_msg=key)


@pytest.mark.parametrize("kw", [{}, {"cost_mode": "dynamic"}, {"cpu_mode": "shared"}])
def test_copies_step_like_the_original(kw: dict) -> None:
    import copy
    import pickle

    env = gym.make(ENV_ID, **kw).unwrapped
    env.reset(seed=1)
    actions = np.random.default_rng(0).uniform(-1, 1, (12, *env.action_space.shape))
    env.step(actions[0].astype(np.float32))
    copies = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    for a in actions[1:].astype(np.float32):
        obs, reward, _, _, info = env.step(a)
        for other in copies:
            obs_c, reward_c, _, _, info_c = other.step(a)
            np.testing.assert_array_equal(obs_c, obs)
            assert reward_c == reward
            for key in info:
                np.testing.assert_array_equal(info_c[key], info[key], err_msg=key)
    assert env.cycle == copies[0].cycle == copies[1].cycle == 12
