"""``evaluate.py compare``: files, columns, determinism, paired gaps, common random numbers."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

import evaluate
from evaluation import compare, report
from evaluation.compare import COLUMNS, TIMING_COLUMNS, Args, Sweep

SCHEMES = ("JointOptimal", "Static5G")  # Static5G needs time_control="action": same traces?
SEEDS = (0, 1)
STEPS = 6
FILES = (
    "results.csv",
    "results.json",
    "summary.md",
    "config.json",
    "per_cycle.npz",
    "summary.csv",
    "cost_by_scheme_default.png",
    "cdf_cost_default.png",
    "allocation_default.png",
)
NUMERIC = [
    c
    for c in COLUMNS
    if c not in ("policy", "kind", "scenario", "param", "value", "trace_sha", "config_sha256")
    and c not in ("sc3env_version", "cost_mode", "scenario_name", "role")
    and c != "bound_certified"
]


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert rows
    return rows


def deterministic_part(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def small_args(out: Path, **kw) -> Args:
    base = {
        "out": out,
        "scenarios": ("default",),
        "seeds": SEEDS,
        "schemes": SCHEMES,
        "steps": STEPS,
        "workers": 1,
        "progress": False,
    }
    return Args(**(base | kw))


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare_a")
    return compare.run(small_args(out)), out


def test_writes_every_file(first):
    _, out = first
    for name in FILES:
        path = out / name
        assert path.exists() and path.stat().st_size > 0, name
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_results_columns_and_finite_values(first):
    _, out = first
    rows = read_csv(out / "results.csv")
    assert tuple(rows[0]) == COLUMNS
    assert len(rows) == len(SCHEMES) * len(SEEDS)
    assert {(r["policy"], int(r["seed"])) for r in rows} == {(p, s) for p in SCHEMES for s in SEEDS}
    for r in rows:
        for c in NUMERIC:
            assert math.isfinite(float(r[c])), (c, r[c])
        assert float(r["summed_excess_cost"]) >= 0
        assert float(r["summed_lqr_cost"]) >= float(r["summed_excess_cost"])
        assert 0 <= float(r["unstable_fraction"]) <= 1
        assert int(r["steps"]) == STEPS and int(r["n_loops"]) == 4
    # The optimum beats the static configuration on every trace.
    cost = {(r["policy"], r["seed"]): float(r["summed_excess_cost"]) for r in rows}
    for s in SEEDS:
        assert cost[("JointOptimal", str(s))] <= cost[("Static5G", str(s))]


def test_provenance_in_every_file(first):
    _, out = first
    cfg = json.loads((out / "config.json").read_text())
    for key in ("args", "policies", "scenarios", "versions", "config_sha256", "git"):
        assert key in cfg
    assert cfg["versions"]["sc3env"] == cfg["versions"]["sc3env"].strip()
    assert compare.config_hash({k: cfg[k] for k in ("args", "policies", "scenarios", "versions")})
    rows = read_csv(out / "results.csv")
    assert {r["config_sha256"] for r in rows} == {cfg["config_sha256"]}
    data = json.loads((out / "results.json").read_text())
    assert data["config"]["config_sha256"] == cfg["config_sha256"]
    assert data["columns"] == list(COLUMNS)
    assert len(data["rows"][0]["per_loop"]["excess_cost"]) == 4
    summary = (out / "summary.md").read_text()
    assert cfg["config_sha256"] in summary and "numpy" in summary
    npz = np.load(out / "per_cycle.npz")
    assert npz["summed_excess_cost"].shape == (len(rows), STEPS)
    from PIL import Image

    with Image.open(out / "cost_by_scheme_default.png") as im:
        assert cfg["config_sha256"] in im.text["Description"]


def test_common_random_numbers(first):
    """Schemes with different env options (time_control) saw the same channel gains."""
    _, out = first
    rows = read_csv(out / "results.csv")
    for s in SEEDS:
        shas = {r["trace_sha"] for r in rows if r["seed"] == str(s)}
        assert len(shas) == 1
    assert len({r["trace_sha"] for r in rows}) == len(SEEDS)
    assert "Common random numbers verified" in (out / "summary.md").read_text()


def test_gap_is_zero_for_the_reference(first):
    outcome, out = first
    st = report.summarize(outcome.rows, "JointOptimal")
    ref = next(s for s in st if s.policy == "JointOptimal")
    assert ref.gap_excess_pct == (0.0, 0.0) and ref.gap_lqr_pct == (0.0, 0.0)
    other = next(s for s in st if s.policy == "Static5G")
    assert other.gap_excess_pct is not None and other.gap_excess_pct[0] > 0
    line = next(
        ln for ln in (out / "summary.md").read_text().splitlines() if ln.startswith("| Joint")
    )
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[4] == cells[5] == "0 (ref.)"


def test_same_seeds_same_table(first, tmp_path):
    _, out = first
    again = compare.run(small_args(tmp_path, plots=False))
    assert deterministic_part(read_csv(out / "results.csv")) == deterministic_part(
        read_csv(tmp_path / "results.csv")
    )
    assert [r.row["summed_excess_cost"] for r in again.results] == [
        float(r["summed_excess_cost"]) for r in read_csv(out / "results.csv")
    ]


def test_paired_statistics():
    m, h = report.mean_ci([1.0, 2.0, 3.0])
    assert m == 2.0 and h == pytest.approx(4.302653 * 1.0 / math.sqrt(3), rel=1e-5)
    assert math.isnan(report.mean_ci([1.0])[1])
    # Paired: a constant 10% gap has a zero-width interval whatever the spread of the costs.
    g = report.paired_gap([1.1, 11.0, 110.0], [1.0, 10.0, 100.0])
    assert g[0] == pytest.approx(10.0) and g[1] == pytest.approx(0.0, abs=1e-9)


def test_cli_sweep_parallel_matches_in_process(tmp_path):
    """The CLI with a sweep on two worker processes gives the in-process table."""
    common = [
        "compare",
        "--scenario",
        "default",
        "--n-seeds",
        "2",
        "--seed0",
        "3",
        "--schemes",
        "EqualShare",
        "PerLoopOptimal",
        "--sweep",
        "bandwidth_hz=1e5,4e5",
        "--steps",
        "4",
        "--no-progress",
    ]
    assert evaluate.main([*common, "--out", str(tmp_path / "par"), "--workers", "2"]) == 0
    assert evaluate.main([*common, "--out", str(tmp_path / "seq"), "--workers", "1"]) == 0
    par = read_csv(tmp_path / "par" / "results.csv")
    assert deterministic_part(par) == deterministic_part(read_csv(tmp_path / "seq" / "results.csv"))
    assert {r["value"] for r in par} == {"100000.0", "400000.0"}
    assert {r["seed"] for r in par} == {"3", "4"}
    assert (tmp_path / "par" / "cost_vs_bandwidth_hz_default.png").exists()
    summary = (tmp_path / "par" / "summary.md").read_text()
    assert "bandwidth_hz = 100 kHz" in summary and "bandwidth_hz = 400 kHz" in summary
    # No JointOptimal run: no gap, said so rather than made up.
    assert "n/a" in summary


def test_parse_args():
    a = compare.parse_args(["--n-seeds", "3", "--seed0", "10", "--sweep", "n_loops=2,4"])
    assert a.seeds == (10, 11, 12)
    assert a.sweep == Sweep("n_loops", (2, 4))
    assert compare.parse_args(["--seeds", "5", "7"]).seeds == (5, 7)
    assert compare.parse_args([]).schemes == compare.DEFAULT_SCHEMES
    assert Sweep.parse("fading=rayleigh,rician").values == ("rayleigh", "rician")
    with pytest.raises(SystemExit):
        compare.parse_args(["--schemes", "NoSuchScheme"])
    with pytest.raises(ValueError):
        Sweep.parse("bandwidth_hz")


def test_no_agents_is_fine_and_bad_agent_path_fails(tmp_path):
    with pytest.raises(FileNotFoundError):
        compare.run(small_args(tmp_path, agents=(tmp_path / "missing",)))


def _tiny_agent(folder: Path, env_kwargs: dict, **config_extra) -> Path:
    """An untrained PPO saved like a shipped agent (tests the agent path without one)."""
    from agents import make_model, make_vec_env, save_agent

    venv = make_vec_env(env_kwargs, n_envs=1, seed=0)
    model = make_model("ppo", venv, {"n_steps": 8, "batch_size": 8}, seed=0)
    config = {"algo": "ppo", "env_kwargs": env_kwargs, "run_name": "tiny", **config_extra}
    return save_agent(folder, model, config)


def test_report_names_an_agents_wider_training_envs(tmp_path):
    """An agent trained with ``train.py --train-env``: the report's note names the overrides
    beside the env it was trained for (provenance of the row)."""
    from evaluation.jobs import agent_spec

    agent = _tiny_agent(
        tmp_path / "wide", {"scenario": "default"}, train_env_kwargs={"shadowing_std_db": 11}
    )
    spec = agent_spec(agent, set())
    assert spec.train_env_kwargs == (("shadowing_std_db", 11),)
    assert spec.trained_env_kwargs == (("scenario", "default"),)
    assert (
        agent_spec(_tiny_agent(tmp_path / "plain", {"scenario": "default"}), set()).train_env_kwargs
        == ()
    )
    out = tmp_path / "out"
    compare.run(small_args(out, schemes=("JointOptimal",), agents=(agent,)))
    text = (out / "summary.md").read_text()
    assert "its training envs with `{'shadowing_std_db': 11}` over them" in text


def test_agent_runs_beside_schemes(tmp_path):
    agent = _tiny_agent(tmp_path / "tiny", {"scenario": "default"})
    outcome = compare.run(
        small_args(tmp_path / "out", schemes=("JointOptimal",), agents=(agent / "model.zip",))
    )
    rows = {(r["policy"], r["seed"]): r for r in outcome.rows}
    assert {p for p, _ in rows} == {"JointOptimal", "PPO:tiny"}
    for s in SEEDS:
        a, j = rows[("PPO:tiny", s)], rows[("JointOptimal", s)]
        assert a["kind"] == "agent" and a["trace_sha"] == j["trace_sha"]
        assert math.isfinite(a["summed_excess_cost"])
        assert a["summed_excess_cost"] >= j["summed_excess_cost"] - 1e-9
    # An agent whose spaces do not fit the compared scenario is refused up front.
    small = _tiny_agent(tmp_path / "k2", {"scenario": "default", "n_loops": 2})
    with pytest.raises(ValueError, match="shapes"):
        compare.run(small_args(tmp_path / "out2", agents=(small,)))
