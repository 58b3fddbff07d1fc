"""``evaluate.py compare``: oracle and causal rows, gaps to the best causal scheme, the
common-random-numbers check across CSI settings, and the dynamic mode's clairvoyant bound,
MPC rows and share of the room (issues 12 and 15)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from evaluation import compare, report
from evaluation.compare import BOUND_POLICY, COLUMNS, Args
from evaluation.report import SUMMARY_COLUMNS

SEEDS = (0, 1, 2)


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert rows
    return rows


def tiny(out: Path, **kw) -> Args:
    base = {
        "out": out,
        "scenarios": ("default",),
        "seeds": SEEDS,
        "steps": 5,
        "workers": 1,
        "progress": False,
        "plots": False,
    }
    return Args(**(base | kw))


def t_half(x: np.ndarray) -> float:
    return float(stats.t.ppf(0.975, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))


def table_rows(summary: str, heading: str) -> dict[str, list[str]]:
    """The table rows (cells by policy) of the section whose heading starts ``heading``."""
    text = summary.split(heading, 1)[1].split("\n## ", 1)[0]
    out = {}
    for line in text.splitlines():
        if line.startswith("| ") and not line.startswith("| Scheme"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            out[cells[0]] = cells
    return out


# -- stationary, delayed CSI: roles, gap to the best causal scheme, CRN across csi_delay --
DELAY_SCHEMES = ("JointOptimal", "SumRate", "CertaintyEquivalent", "Predictive", "EqualShare")


@pytest.fixture(scope="module")
def delay_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("roles")
    args = tiny(out, schemes=DELAY_SCHEMES, sweep=compare.Sweep("csi_delay", (0, 2)))
    return compare.run(args), out


def test_roles_in_csv_and_summary(delay_sweep):
    _, out = delay_sweep
    rows = read_csv(out / "results.csv")
    assert tuple(rows[0]) == COLUMNS
    role = {r["policy"]: r["role"] for r in rows}
    assert role == {
        "JointOptimal": "oracle",
        "SumRate": "oracle",
        "CertaintyEquivalent": "causal",
        "Predictive": "causal",
        "EqualShare": "causal",
    }
    for r in rows:  # the role follows `privileged`; nothing here reads the future
        assert r["role"] == ("oracle" if r["privileged"] == "1" else "causal")
        assert r["noncausal"] == "0"
    # Stationary mode: no planning references were added.
    assert not any(r["kind"] == "bound" or r["policy"].startswith("MPC") for r in rows)
    summary = (out / "summary.md").read_text()
    section = summary.split("## `default`, csi_delay = 2", 1)[1].split("\n## ", 1)[0]
    oracle, causal = section.split("*Causal rows")
    assert "*Oracle rows" in oracle
    for name in ("JointOptimal", "SumRate"):
        assert f"| {name} | oracle |" in oracle and f"| {name} |" not in causal
    for name in ("CertaintyEquivalent", "Predictive", "EqualShare"):
        assert f"| {name} | causal |" in causal and f"| {name} |" not in oracle


def test_gap_to_best_causal_recomputed_from_the_csv(delay_sweep):
    _, out = delay_sweep
    rows = read_csv(out / "results.csv")
    summary_rows = read_csv(out / "summary.csv")
    assert tuple(summary_rows[0]) == SUMMARY_COLUMNS
    data = json.loads((out / "results.json").read_text())
    assert data["summary_columns"] == list(SUMMARY_COLUMNS)
    md = (out / "summary.md").read_text()
    for value in ("0", "2"):
        cost: dict[str, dict[int, float]] = {}
        for r in rows:
            if r["value"] == value:
                cost.setdefault(r["policy"], {})[int(r["seed"])] = float(r["summed_excess_cost"])
        # The best causal scheme, independently: least mean excess among the causal ones.
        causal = [p for p in DELAY_SCHEMES if p in ("CertaintyEquivalent", "Predictive")]
        causal.append("EqualShare")
        means = {p: np.mean([cost[p][s] for s in SEEDS]) for p in causal}
        best = min(means, key=lambda p: (means[p], p))
        here = {r["policy"]: r for r in summary_rows if r["value"] == value}
        assert {r["best_causal"] for r in here.values()} == {best}
        table = table_rows(md, f"## `default`, csi_delay = {value}")
        head = next(
            ln
            for ln in md.split(f"## `default`, csi_delay = {value}", 1)[1].splitlines()
            if ln.startswith("| Scheme")
        )
        assert f"Gap to best causal ({best})" in head
        col = [c.strip() for c in head.strip().strip("|").split("|")].index(
            f"Gap to best causal ({best}), excess (%)"
        )
        for p in DELAY_SCHEMES:
            c = np.array([cost[p][s] for s in SEEDS])
            b = np.array([cost[best][s] for s in SEEDS])
            gaps = 100 * (c - b) / b
            m, h = float(gaps.mean()), t_half(gaps)
            got = here[p]
            assert float(got["gap_best_causal_excess_pct"]) == pytest.approx(m, abs=1e-9)
            if p == best:
                assert m == 0 and table[p][col] == "0 (ref.)"
            elif np.all(c == b):  # an exact tie (no delay: CE and Predictive coincide)
                assert table[p][col] == "0"
            else:
                assert float(got["gap_best_causal_excess_half_pct"]) == pytest.approx(h, rel=1e-9)
                assert table[p][col] == f"{m:+.1f} [{m - h:+.1f}, {m + h:+.1f}]"
            # ... and the gap to the oracle as before.
            o = np.array([cost["JointOptimal"][s] for s in SEEDS])
            g_o = 100 * (c - o) / o
            assert float(got["gap_ref_excess_pct"]) == pytest.approx(g_o.mean(), abs=1e-9)
            assert got["role"] == ("oracle" if p in ("JointOptimal", "SumRate") else "causal")
    # Agents are not candidates for the best causal scheme (stats of a made-up agent row).
    fake = [
        dict(r, policy="PPO:x", kind="agent", summed_excess_cost=0.0)
        for r in data["rows"]
        if r["policy"] == "EqualShare"
    ]
    st = report.summarize(data["rows"] + fake, "JointOptimal")
    assert {s.best_causal for s in st} <= {"CertaintyEquivalent", "Predictive", "EqualShare"}


def test_crn_verified_across_csi_delay(delay_sweep):
    outcome, out = delay_sweep
    rows = read_csv(out / "results.csv")
    for s in SEEDS:  # one true trace per seed, whatever the delay
        assert len({r["trace_sha"] for r in rows if r["seed"] == str(s)}) == 1
    assert len({r["trace_sha"] for r in rows}) == len(SEEDS)
    summary = (out / "summary.md").read_text()
    assert "Common random numbers verified" in summary
    assert "across every value of `csi_delay`" in summary
    assert report.trace_mismatches(outcome.rows, across_values=True) == []


def test_crn_violation_across_csi_delay_is_reported(tmp_path, monkeypatch):
    """Traces that differ between delays (as the old dB-noise bug made them) are caught,
    although every policy agrees within each delay."""
    from evaluation import jobs

    real = jobs._TraceRecorder.sha

    def sha(self) -> str:
        return real(self) + f"-d{self.core.scenario.csi_delay}"

    monkeypatch.setattr(jobs._TraceRecorder, "sha", sha)
    args = tiny(
        tmp_path,
        schemes=("JointOptimal", "CertaintyEquivalent"),
        seeds=(0, 1),
        steps=3,
        sweep=compare.Sweep("csi_delay", (0, 1)),
    )
    outcome = compare.run(args)
    # Within each delay the check passes (the old check would have said "verified").
    assert report.trace_mismatches(outcome.rows) == []
    bad = report.trace_mismatches(outcome.rows, across_values=True)
    assert bad == ["default seed=0", "default seed=1"]
    summary = (tmp_path / "summary.md").read_text()
    assert "WARNING: common random numbers violated" in summary
    assert "Common random numbers verified" not in summary
    assert "default seed=0" in summary


def test_channel_changing_sweep_keeps_the_within_value_check(tmp_path):
    args = tiny(
        tmp_path,
        schemes=("EqualShare",),
        seeds=(0,),
        steps=2,
        sweep=compare.Sweep("n_loops", (2, 3)),
    )
    outcome = compare.run(args)
    assert len({r["trace_sha"] for r in outcome.rows}) == 2  # the traces differ: legitimately
    summary = (tmp_path / "summary.md").read_text()
    assert "Common random numbers verified: on every (scenario, value, seed)" in summary
    assert "may change the channel" in summary
    assert "TRACE_NEUTRAL_PARAMS" not in summary
    assert "n_loops" not in compare.TRACE_NEUTRAL_PARAMS
    assert {"csi_delay", "csi_noise_std_db", "csi_estimation_nmse", "cost_mode"} <= (
        compare.TRACE_NEUTRAL_PARAMS
    )


# -- dynamic mode: the clairvoyant bound, MPC rows, the share of the room ------------------
DYN_SCHEMES = ("JointOptimal", "EqualShare", "MPC-H1")


@pytest.fixture(scope="module")
def dynamic(tmp_path_factory):
    out = tmp_path_factory.mktemp("dyn")
    args = tiny(out, schemes=DYN_SCHEMES, cost_mode="dynamic", steps=6, mpc=(2,))
    return compare.run(args), out


def test_dynamic_rows_and_labels(dynamic):
    outcome, out = dynamic
    rows = read_csv(out / "results.csv")
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    assert policies == [*DYN_SCHEMES, "Clairvoyant", "MPC-H2", BOUND_POLICY]
    assert len(outcome.results) == 5 * len(SEEDS)  # the bound rows are not runs
    for r in rows:
        planning = r["policy"].startswith("MPC") or r["policy"].startswith("Clairvoyant")
        assert r["noncausal"] == ("1" if planning else "0")
        assert r["role"] == ("causal" if r["policy"] == "EqualShare" else "oracle")
    bound_rows = [r for r in rows if r["policy"] == BOUND_POLICY]
    assert len(bound_rows) == len(SEEDS)
    assert all(r["kind"] == "bound" and r["privileged"] == "1" for r in bound_rows)
    # Columns without meaning for a bound are empty, never NaN.
    assert all(r["unstable_fraction"] == "" and r["decision_time_mean_s"] == "" for r in bound_rows)
    data = json.loads((out / "results.json").read_text())  # strict JSON: no NaN
    b_json = [r for r in data["rows"] if r["policy"] == BOUND_POLICY]
    assert all(r["bound"]["certified"] is (not r["bound"]["cap_can_pay"]) for r in b_json)
    assert data["config"]["clairvoyant_bound"] is True
    summary = (out / "summary.md").read_text()
    assert "| Clairvoyant bound | bound, non-causal |" in summary
    assert "| MPC-H2 | oracle, non-causal |" in summary
    assert "Share of room" in summary and "non-causal" in summary
    assert "Clairvoyant bound certified" in summary


def test_bound_is_below_every_policy_per_seed(dynamic):
    _, out = dynamic
    rows = read_csv(out / "results.csv")
    for s in SEEDS:
        here = {r["policy"]: float(r["summed_excess_cost"]) for r in rows if r["seed"] == str(s)}
        b = here.pop(BOUND_POLICY)
        for p, c in here.items():
            assert b <= c * (1 + 1e-9), (s, p, b, c)
        # Replayed clairvoyant schedule: at its bound when certified.
        assert here["Clairvoyant"] <= here["JointOptimal"] + 1e-9
        assert here["MPC-H1"] == pytest.approx(here["JointOptimal"], rel=1e-6)


def test_shares_recomputed_from_the_csv(dynamic):
    _, out = dynamic
    rows = read_csv(out / "results.csv")
    assert {r["bound_certified"] for r in rows if r["kind"] != "bound"} == {""}
    certified = [
        int(r["seed"]) for r in rows if r["kind"] == "bound" and r["bound_certified"] == "1"
    ]
    seeds = certified or list(SEEDS)  # the share is over the certified seeds
    cost: dict[str, np.ndarray] = {}
    for p in dict.fromkeys(r["policy"] for r in rows):
        per = {int(r["seed"]): float(r["summed_excess_cost"]) for r in rows if r["policy"] == p}
        cost[p] = np.array([per[s] for s in seeds])
    m, b = cost["JointOptimal"], cost[BOUND_POLICY]
    got = {r["policy"]: r for r in read_csv(out / "summary.csv")}
    md = table_rows((out / "summary.md").read_text(), "## `default`")
    for p, c in cost.items():
        share = (m - c).sum() / (m - b).sum()
        assert float(got[p]["share_of_room"]) == pytest.approx(share, rel=1e-9, abs=1e-12)
        # Delta-method half-width of the paired ratio, where the room is clearly positive.
        y = m - b
        if y.mean() - t_half(y) > 0:
            d = (m - c) - share * y
            half = t_half(d) / y.mean()
            assert float(got[p]["share_of_room_half"]) == pytest.approx(half, rel=1e-6, abs=1e-12)
            assert md[p][-1] == f"{share:.2f} [{share - half:.2f}, {share + half:.2f}]"
        else:
            assert got[p]["share_of_room_half"] == ""
            assert md[p][-1] == f"{share:.2f}"
    assert float(got["JointOptimal"]["share_of_room"]) == 0.0
    assert float(got[BOUND_POLICY]["share_of_room"]) == pytest.approx(1.0)
    # MPC with H = 1 is the myopic optimum: its share is JointOptimal's, 0.
    assert float(got["MPC-H1"]["share_of_room"]) == pytest.approx(0.0, abs=1e-4)
    assert float(got["Clairvoyant"]["share_of_room"]) == pytest.approx(1.0, abs=1e-4)
    assert float(got["EqualShare"]["share_of_room"]) < 0
    assert {r["share_seeds"] for r in got.values()} == {" ".join(map(str, seeds))}


def test_share_leaves_uncertified_seeds_out(dynamic):
    """A seed whose bound is not certified (valid but loose) is left out of the share."""
    outcome, _ = dynamic
    rows = [dict(r) for r in outcome.rows]
    for r in rows:
        if r["kind"] == "bound" and r["seed"] == SEEDS[0]:
            r["bound_certified"] = False
            r["summed_excess_cost"] -= 10.0  # a loose bound: far below
    st = {s.policy: s for s in report.summarize(rows, "JointOptimal")}
    keep = SEEDS[1:]
    cost = {
        p: np.array(
            [
                next(r for r in rows if r["policy"] == p and r["seed"] == s)["summed_excess_cost"]
                for s in keep
            ]
        )
        for p in ("JointOptimal", "MPC-H2", BOUND_POLICY)
    }
    want = report.share_of_room(cost["MPC-H2"], cost["JointOptimal"], cost[BOUND_POLICY])
    assert st["MPC-H2"].share_seeds == keep and st["MPC-H2"].share_certified
    assert st["MPC-H2"].share[0] == pytest.approx(want[0], rel=1e-12)
    # With every bound uncertified, all seeds are used and the shares flagged conservative.
    for r in rows:
        if r["kind"] == "bound":
            r["bound_certified"] = False
    st = {s.policy: s for s in report.summarize(rows, "JointOptimal")}
    assert st["MPC-H2"].share_seeds == SEEDS and not st["MPC-H2"].share_certified
    assert "none certified: conservative" in "\n".join(
        report.summary_table(list(st.values()), "JointOptimal")
    )


def test_share_of_room_function():
    m = np.array([10.0, 20.0, 30.0])
    b = m - np.array([2.0, 2.1, 1.9])  # the room is clearly positive
    r, h = report.share_of_room(m - 0.5 * (m - b), m, b)
    assert r == pytest.approx(0.5) and h == pytest.approx(0.0, abs=1e-12)
    # A noisy share: the delta-method half-width, by hand.
    c = m - np.array([1.0, 1.5, 0.5])
    r, h = report.share_of_room(c, m, b)
    assert r == pytest.approx(3.0 / 6.0)
    d = np.array([1.0, 1.5, 0.5]) - 0.5 * np.array([2.0, 2.1, 1.9])
    assert h == pytest.approx(4.302652729911275 * d.std(ddof=1) / math.sqrt(3) / 2.0)
    # A room whose interval reaches 0: the share, but no interval.
    r, h = report.share_of_room(m - 0.5 * np.array([2.0, 4.0, 6.0]), m, m - [2.0, 4.0, 6.0])
    assert r == pytest.approx(0.5) and math.isnan(h)
    assert report.share_of_room(m, m, b) == (0.0, 0.0)
    assert all(math.isnan(v) for v in report.share_of_room(m, m, m))  # no room
    r1, h1 = report.share_of_room([9.0], [10.0], [8.0])
    assert r1 == 0.5 and math.isnan(h1)


def test_no_clairvoyant_flag_and_cli(tmp_path):
    args = compare.parse_args(["--cost-mode", "dynamic", "--no-clairvoyant", "--mpc"])
    assert args.clairvoyant is False and args.mpc == ()
    assert compare.parse_args(["--mpc", "2", "3"]).mpc == (2, 3)
    assert compare.parse_args([]).clairvoyant is None
    outcome = compare.run(
        tiny(
            tmp_path,
            schemes=("JointOptimal",),
            cost_mode="dynamic",
            seeds=(0,),
            steps=2,
            clairvoyant=False,
            mpc=(3,),
        )
    )
    assert {r["policy"] for r in outcome.rows} == {"JointOptimal", "MPC-H3"}
    assert "Share of room" not in (tmp_path / "summary.md").read_text()
    # Asked for where it cannot run: refused up front.
    with pytest.raises(ValueError, match="cost_mode=dynamic"):
        compare.prepare(tiny(tmp_path / "x", schemes=("JointOptimal",), clairvoyant=True))
