"""The paper reproduction (evaluation.paper, evaluate.py) on coarse grids."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

import evaluate
from baselines.optimal import optimal_allocation_sweep
from evaluation import paper
from sc3env import LoopConfig

SCHEMES = ("optimal", "sumrate_text", "sumrate_raw", "static")


def read_csv(path):
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert rows
    return rows


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    args = paper.parse_args(["--out", str(out), "--coarse", "--no-progress"])
    assert args.fig2_points == 41 and not args.progress
    return out, paper.run(args)


@pytest.fixture(scope="module")
def out_dir(results):
    return results[0]


def test_files_exist(out_dir):
    for name in (
        "fig2_lqr_vs_bandwidth.png",
        "fig2_lqr_vs_bandwidth.csv",
        "fig3_ul_dl_bits.png",
        "fig3_ul_dl_bits.csv",
        "fig4_lqr_contour.png",
        "fig4_lqr_contour.csv",
        "fig4_level_line.csv",
        "summary.md",
        "config.json",
    ):
        path = out_dir / name
        assert path.is_file() and path.stat().st_size > 0, name
        if name.endswith(".png"):
            assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_fig2_csv(out_dir):
    rows = read_csv(out_dir / "fig2_lqr_vs_bandwidth.csv")
    assert len(rows) == 41
    b = np.array([float(r["bandwidth_hz"]) for r in rows])
    assert np.all(np.diff(b) > 0)
    cost = {s: np.array([float(r[f"lqr_cost_{s}"]) for r in rows]) for s in SCHEMES}
    stable = {s: np.array([r[f"stable_{s}"] == "1" for r in rows]) for s in SCHEMES}
    for s in SCHEMES:
        # Finite exactly where stable, and never below the full-information floor.
        assert np.array_equal(np.isfinite(cost[s]), stable[s])
        assert np.all(cost[s][stable[s]] >= 1.0)
        assert stable[s].any() and not stable[s].all()
    # The proposed scheme is never worse than any other (it is the optimum), and it is
    # stable wherever another one is.
    for s in SCHEMES[1:]:
        assert np.all(stable["optimal"] | ~stable[s])
        both = stable[s]
        assert np.all(cost["optimal"][both] <= cost[s][both] * (1 + 1e-12))


def test_stability_edges(results):
    loop = LoopConfig.paper()
    edges = results[1]["fig2"]["edges_hz"]
    assert set(edges) == set(SCHEMES)
    schemes = {s.key: s for s in paper._schemes(loop, 100.0)}
    for key, edge in edges.items():
        assert 1e3 < edge < 1e7
        around = schemes[key].sweep(np.array([edge * (1 - 1e-7), edge * (1 + 1e-7)]))
        assert list(np.asarray(around.stable)) == [False, True], key
    # The optimum needs the least bandwidth; at its edge D* equals log2|det A|.
    assert edges["optimal"] == min(edges.values())
    at = optimal_allocation_sweep(loop, bandwidth_hz=edges["optimal"])
    assert float(at.task_bits) == pytest.approx(loop.log2_det_a, rel=1e-8)


def test_fig3_csv(out_dir):
    rows = read_csv(out_dir / "fig3_ul_dl_bits.csv")
    assert [r["scheme"] for r in rows] == list(SCHEMES)
    loop = LoopConfig.paper()
    for r in rows:
        ul, dl, d = float(r["ul_task_bits"]), float(r["dl_bits"]), float(r["task_bits"])
        assert all(math.isfinite(x) and x > 0 for x in (ul, dl, d))
        assert d == pytest.approx(min(ul, dl), rel=1e-12)
        assert float(r["bandwidth_ul_hz"]) + float(r["bandwidth_dl_hz"]) <= 1e6 * (1 + 1e-12)
        total = float(r["time_ul_s"]) + float(r["time_comp_s"]) + float(r["time_dl_s"])
        assert total <= loop.cycle_s * (1 + 1e-9)
        expected = "balanced" if ul == pytest.approx(dl, rel=1e-6) else ("DL" if ul > dl else "UL")
        assert r["bottleneck"] == expected
    opt = rows[0]
    assert opt["bottleneck"] == "balanced"
    assert all(float(opt["lqr_cost"]) <= float(r["lqr_cost"]) for r in rows)


def test_fig4_csv_and_level_line(out_dir):
    rows = read_csv(out_dir / "fig4_lqr_contour.csv")
    assert len(rows) == 41 * 41
    cost = np.array([float(r["lqr_cost"]) for r in rows])
    stable = np.array([r["stable"] == "1" for r in rows])
    assert np.array_equal(np.isfinite(cost), stable)
    assert stable.any() and not stable.all()
    # The grid shows both sides of the 1.2 line.
    assert (cost[stable] < paper.LEVEL).any() and (cost[stable] > paper.LEVEL).any()
    # The root-found line really is the l* = 1.2 level set.
    line = read_csv(out_dir / "fig4_level_line.csv")
    f = np.array([float(r["cpu_hz"]) for r in line])
    b = np.array([float(r["bandwidth_hz"]) for r in line])
    at = optimal_allocation_sweep(LoopConfig.paper(), bandwidth_hz=b, cpu_hz=f)
    np.testing.assert_allclose(np.asarray(at.lqr_cost), paper.LEVEL, rtol=1e-9)
    assert np.all(np.diff(b[np.argsort(f)]) <= 0)  # more CPU, less bandwidth


def test_level_set_numbers():
    loop = LoopConfig.paper()
    ls = paper.LevelSet(loop, paper.LEVEL)
    assert ls.task_bits == pytest.approx(50 + 50 * math.log2(6), rel=1e-14)
    nums = paper.fig4_numbers(ls)
    for o in nums["bandwidth_offsets"]:
        assert o["delta_b_hz"] > 0
        for key in ("f_to_hz", "f_from_hz"):
            b_here = ls.bandwidth_at(o[key])
            at = optimal_allocation_sweep(loop, bandwidth_hz=b_here, cpu_hz=o[key])
            assert float(at.lqr_cost) == pytest.approx(paper.LEVEL, rel=1e-10)
    f_4k = nums["f_to_where_1ghz_offset_is_4khz_hz"]
    assert ls.bandwidth_at(f_4k) - ls.bandwidth_at(f_4k + 1e9) == pytest.approx(4e3, rel=1e-6)
    b110 = nums["b_from_where_20khz_offsets_110mhz_hz"]
    assert ls.cpu_at(b110) - ls.cpu_at(b110 + 2e4) == pytest.approx(110e6, rel=1e-6)
    # The asymptotes bound the line.
    assert ls.bandwidth_at(1e12) == pytest.approx(nums["bandwidth_min_hz"], rel=1e-3)
    assert ls.cpu_at(1e12) == pytest.approx(nums["cpu_min_hz"], rel=1e-3)


def test_summary_and_config(out_dir):
    text = (out_dir / "summary.md").read_text()
    for needle in ("Anchor", "Fig. 2", "Fig. 3", "Fig. 4", "bottleneck", "4 kHz", "110 MHz"):
        assert needle in text
    assert "MISMATCH" not in text
    cfg = json.loads((out_dir / "config.json").read_text())
    assert cfg["loop"]["bandwidth_hz"] == LoopConfig.paper().bandwidth_hz
    assert cfg["versions"]["numpy"] == np.__version__


def test_evaluate_dispatch(tmp_path, monkeypatch, capsys):
    out = tmp_path / "p"
    calls = []
    monkeypatch.setattr(paper, "main", lambda argv: calls.append(argv) or 0)
    assert evaluate.main(["paper", "--out", str(out)]) == 0
    assert calls == [["--out", str(out)]]
    monkeypatch.setitem(
        evaluate.SUBCOMMANDS,
        "missing",
        evaluate.Subcommand("missing", "evaluation.not_a_module_xyz", "test"),
    )
    assert evaluate.main(["missing"]) == 2
    assert "not available" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main(["no-such-subcommand"])


def test_args_validation(tmp_path):
    with pytest.raises(ValueError, match="fig2_points"):
        paper.Args(out=tmp_path, fig2_points=2)
    with pytest.raises(ValueError, match="d0_bits"):
        paper.Args(out=tmp_path, d0_bits=-1.0)
