"""Tests for dvac.bench.report: every figure is written, referenced and sized; headlines come from data."""

from __future__ import annotations

import base64
import json
import re
import struct
from pathlib import Path

import numpy as np
import pytest

from bench.synthetic import DEFAULT_SYNTHETIC_METHODS, PEER_SYNTHETIC_METHODS, write_synthetic_run
from dvac.bench import analysis as A
from dvac.bench import report as R
from dvac.bench.report import figures as F
from dvac.bench.report.frontier_figures import frontier_figure, place_labels
from dvac.bench.report.headline_text import ci_side, fmt_gap
from dvac.bench.stats import paired_breakdown
from dvac.records import atomic_write_json, episode_record, trace_entry, write_episodes
from dvac.rundir import EPISODES_DIR, FORMAT_VERSION, UnitKey, episodes_path

METHODS = {
    "fixed-4": {"kind": "fixed", "n": 4},
    "fixed-8": {"kind": "fixed", "n": 8},
    "dvac-alpha2": {"kind": "dvac", "alpha": 2.0, "tau": None, "tail": 5, "window": 5, "n_min": 1, "n_max": None},
    "dvac-tau0.01": {"kind": "dvac", "alpha": None, "tau": 0.01, "tail": 5, "window": 5, "n_min": 1, "n_max": None},
}


def _png_size(path: Path) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path.name} is not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, R.ReportPaths]:
    run_dir = write_synthetic_run(tmp_path_factory.mktemp("rep") / "run", tasks=("reach-v3", "peg-insert-side-v3"),
                                  conditions=("clean", "perturbed"), methods=METHODS, episodes_per_unit=6,
                                  chunk_size=8, max_steps=50, seed=11)
    return run_dir, R.build_report(run_dir, latency_s=0.2)


def test_report_writes_and_references_every_figure(report: tuple[Path, R.ReportPaths]) -> None:
    run_dir, paths = report
    figures = sorted((run_dir / "figures").glob("*.png"))
    assert sorted(paths.figures) == figures
    names = {p.name for p in figures}
    assert {"vtotal_by_phase.png", "phase_corr_tau.png", "phase_corr_alpha.png", "exec_hist.png",
            "success_vs_replans.png", "episode_mean_vtotal.png", "episode_vtotal_corr.png", "future_r_vs_k.png",
            "timeline_reach-v3.png", "timeline_peg-insert-side-v3.png"} | {
            f"frontier_{t}__{c}.png" for t in ("reach-v3", "peg-insert-side-v3") for c in ("clean", "perturbed")} == names
    width, height = (round(s * R.FIGURE_DPI) for s in R.FIGURE_SIZE_IN)
    markdown = paths.markdown.read_text()
    page = paths.html.read_text()
    for fig in figures:
        assert fig.stat().st_size > 1000, f"{fig.name} is (nearly) empty"
        assert _png_size(fig) == (width, height), fig.name
        assert f"(figures/{fig.name})" in markdown
        # The HTML embeds the very bytes of each figure.
        match = re.search(rf"data-file='{re.escape(fig.name)}' src='data:image/png;base64,([A-Za-z0-9+/=]+)'", page)
        assert match is not None, f"{fig.name} not embedded in report.html"
        assert base64.b64decode(match.group(1)) == fig.read_bytes()
    assert page.count("<img") == len(figures) and "src='figures/" not in page  # self-contained: no external image


def test_report_tables_and_headlines_come_from_the_data(report: tuple[Path, R.ReportPaths]) -> None:
    run_dir, paths = report
    summary = json.loads(paths.summary.read_text())
    run = A.load_run(run_dir)
    sweep = json.loads(paths.analysis.read_text())["sweep"]
    assert [e["label"] for e in sweep] == [c.label for c in A.default_sweep_settings(A.select_episodes(run))]
    markdown = paths.markdown.read_text()
    for heading in ("## Headline", "## Summary", "## Cost frontier", "## Against the default fixed baseline (fixed-4)",
                    "## Paired breakdown", "## Phase-label sanity", "## Latency-aware task time",
                    "## Offline phase-correlation scan", "### reach-v3 / perturbed (6 layout seeds)",
                    "### Pooled over the 4 cases"):
        assert heading in markdown
    assert "time @ 0.2 s" in markdown
    # One headline per task/condition (their wording: test_known_run_summary_and_headline_by_hand).
    rows = {(r["task"], r["condition"], r["method"]): r for r in summary["rows"]}
    lines = R.headlines(run, summary)
    assert len(lines) == 4 + 4 + 1 + 1  # DVAC vs best fixed, frontier per case, pooled frontier, Holm
    for line, (task, condition) in zip(lines[:4], [(t, c) for t in ("reach-v3", "peg-insert-side-v3")
                                               for c in ("clean", "perturbed")], strict=True):
        assert line.startswith(f"{task} / {condition}: DVAC α=2 (dvac-alpha2): ")
        assert f"- {line}\n" in markdown
    # The frontier sentences quote each case's gaps from summary.json and call a winner only on a CI above zero.
    for line, (task, condition) in zip(lines[4:8], [(t, c) for t in ("reach-v3", "peg-insert-side-v3")
                                                    for c in ("clean", "perturbed")], strict=True):
        assert line.startswith(f"{task} / {condition}, cost frontier (")
        assert "over 6 layout seeds, 2000 resamples" in line
        dvac_rows = [rows[(task, condition, m)] for m in ("dvac-alpha2", "dvac-tau0.01")]
        above = [r for r in dvac_rows if ci_side(r["frontier_gap_ci95"]) > 0]
        if above:
            for r in above:
                assert f"{r['method']} {fmt_gap(r['frontier_gap'], r['frontier_gap_ci95'])}" in line
        else:
            best = max(dvac_rows, key=lambda r: r["frontier_gap"])
            assert (f"no method's CI lies above zero, so none beats the frontier (best: {best['method']} "
                    f"{fmt_gap(best['frontier_gap'], best['frontier_gap_ci95'])})") in line
        assert "Null model: fewer than 2 random-length methods ran here, so there is no null gap." in line
        assert "No oracle ran here" in line
    assert lines[8].startswith("Pooled over the 4 cases")
    survivors = [p for p in summary["paired"] if p["p_holm"] < 0.05]
    assert lines[9].startswith(f"Paired McNemar tests: {len(summary['paired'])} in the run")
    assert f"{len(survivors)} survive Holm's step-down adjustment" in lines[9]
    # The tables: the Holm column and one frontier row per method and case, sorted by frontier gap.
    assert "| p | p (Holm) |" in markdown
    for task in ("reach-v3", "peg-insert-side-v3"):
        for condition in ("clean", "perturbed"):
            case_rows = sorted((r for r in summary["rows"] if (r["task"], r["condition"]) == (task, condition)),
                               key=lambda r: -r["frontier_gap"])
            section = markdown.split(f"### {task} / {condition} (")[1].split("###")[0]
            table_methods = [line.split(" | ")[0].lstrip("| ") for line in section.splitlines()
                             if line.startswith("| ") and (" | dvac | " in line or " | fixed | " in line)]
            assert table_methods == [r["method"] for r in case_rows]
    assert "Complete run" in markdown


# A run whose every episode is written out below, so that its summary and headline are known by hand: one case,
# six layout seeds, 40 steps per episode, four methods.
KNOWN_SEEDS = (1_000_000, 1_000_007, 1_000_014, 1_000_021, 1_000_028, 1_000_035)
KNOWN_EPISODES = {  # method: (success per seed, executed lengths of every episode's calls)
    "fixed-4": ((True, True, True, True, False, False), [4] * 10),
    "fixed-8": ((True, True, False, False, False, False), [8] * 5),
    "dvac-alpha2": ((True,) * 6, [8, 8, 4, 4, 8, 8]),
    "dvac-tau0.01": ((True, True, True, False, False, False), [5] * 8),
}


def _write_known_run(run_dir: Path) -> Path:
    steps, chunk_size, num_steps = 40, 8, 10
    (run_dir / EPISODES_DIR).mkdir(parents=True)
    operating = [1 if 10 <= s < 20 else 0 for s in range(steps)]
    units = []
    for method, (successes, lengths) in KNOWN_EPISODES.items():
        strategy = METHODS[method]
        units.append({"task": "t", "condition": "clean", "method": method, "seeds": list(KNOWN_SEEDS)})
        starts = np.cumsum([0, *lengths[:-1]])
        variance = [0.001 * (k + 1) for k in range(chunk_size)]
        trace = [trace_entry(step=int(s), n_exec=n, tau=0.01 if strategy["kind"] == "dvac" else None,
                             v_total=sum(variance), variance=variance) for s, n in zip(starts, lengths, strict=True)]
        records = [episode_record(task="t", condition="clean", method=method, strategy=strategy, seed=seed,
                                  success=success, steps=steps, steps_to_success=37 if success else None,
                                  policy_calls=len(lengths), nfe=len(lengths) * num_steps, exec_lengths=lengths,
                                  inference_time_s=0.02 * len(lengths), sim_time_s=0.1, chunk_size=chunk_size,
                                  operating=operating, trace=trace)
                   for seed, success in zip(KNOWN_SEEDS, successes, strict=True)]
        write_episodes(episodes_path(run_dir, UnitKey("t", "clean", method)), records)
    atomic_write_json(run_dir / "run.json", {
        "format_version": FORMAT_VERSION, "preset": "known", "config": {}, "versions": {},
        "expected_units": units, "policy_latency_s": 0.02, "control_period_s": 0.0125,
    })
    return run_dir


def test_known_run_summary_and_headline_by_hand(tmp_path: Path) -> None:
    """Every number below is worked out from KNOWN_EPISODES, not by the code under test.

    Wilson 95 % intervals (z = 1.95996) of k/6: 6/6 [0.6097, 1], 4/6 [0.3000, 0.9032], 3/6 [0.1876, 0.8124],
    2/6 [0.0968, 0.7000]. Task time = 40 steps * 0.0125 s + calls * 0.02 s. Exact McNemar on the discordant
    seeds: p = min(1, 2 P[Binomial(b + c, 1/2) <= min(b, c)]); Holm over the 4 paired tests multiplies the
    sorted p-values (0.125, 0.5, 1, 1) by 4, 3, 2, 1, carries the running maximum and caps at 1.
    """
    paths = R.build_report(_write_known_run(tmp_path / "run"), latency_s=0.2)
    summary = json.loads(paths.summary.read_text())
    rows = {r["method"]: r for r in summary["rows"]}
    expected = {  # success, Wilson CI, replans, exec length, calls per 100 steps, task time (s)
        "fixed-4": (4 / 6, (0.29999, 0.90323), 10.0, 4.0, 25.0, 0.7),
        "fixed-8": (2 / 6, (0.09677, 0.70001), 5.0, 8.0, 12.5, 0.6),
        "dvac-alpha2": (1.0, (0.60967, 1.0), 6.0, 40 / 6, 15.0, 0.62),
        "dvac-tau0.01": (0.5, (0.18762, 0.81238), 8.0, 5.0, 20.0, 0.66),
    }
    assert list(rows) == list(expected)
    for method, (success, ci, replans, exec_len, per_100, time_s) in expected.items():
        row = rows[method]
        assert (row["episodes"], row["steps_mean"], row["nfe_mean"]) == (6, 40.0, 10 * replans), method
        assert row["success_rate"] == pytest.approx(success)
        assert row["success_ci95"] == pytest.approx(ci, abs=1e-5)
        assert row["replans_mean"] == replans and row["exec_len_mean"] == pytest.approx(exec_len)
        assert row["calls_per_100_steps"] == pytest.approx(per_100)
        assert row["task_time_s_mean"] == pytest.approx(time_s)
    paired = {(p["dvac_method"], p["baseline_method"]): p for p in summary["paired"]}
    assert {k: (p["n_pairs"], p["both"], p["dvac_only"], p["baseline_only"], p["neither"], p["p_value"], p["p_holm"])
            for k, p in paired.items()} == {
        ("dvac-alpha2", "fixed-4"): (6, 4, 2, 0, 0, 0.5, 1.0),
        ("dvac-alpha2", "fixed-8"): (6, 2, 4, 0, 0, 0.125, 0.5),
        ("dvac-tau0.01", "fixed-4"): (6, 3, 0, 1, 2, 1.0, 1.0),
        ("dvac-tau0.01", "fixed-8"): (6, 2, 1, 0, 3, 1.0, 1.0),
    }
    headline = (
        "t / clean: DVAC α=2 (dvac-alpha2): 1.00 [0.61, 1.00] vs best fixed fixed-4 0.67 [0.30, 0.90], "
        "replans 6.0 vs 10.0; McNemar p=0.5 on 6 paired seeds (2 DVAC-only vs 0 baseline-only successes): "
        "not significant at 0.05; Holm-adjusted over the run's 4 paired tests p=1, not significant. "
        "Other DVAC settings: dvac-tau0.01 0.50 (8.0 replans)."
    )
    assert R.headlines(A.load_run(tmp_path / "run"), summary)[0] == headline
    assert f"- {headline}\n" in paths.markdown.read_text()
    assert ("Paired McNemar tests: 4 in the run" in paths.markdown.read_text()
            and "0 survive Holm's step-down adjustment" in paths.markdown.read_text())


def test_headline_verdicts(tmp_path: Path) -> None:
    run_dir = write_synthetic_run(tmp_path / "run", tasks=("t",), methods={"fixed-8": METHODS["fixed-8"],
                                  "dvac-alpha2": METHODS["dvac-alpha2"]}, episodes_per_unit=2, chunk_size=8,
                                  max_steps=40)
    run = A.load_run(run_dir)
    summary = A.summarize(run)
    pair = summary["paired"][0]

    def verdict(both: int, base_only: int, dvac_only: int) -> str:
        p = paired_breakdown([True] * both + [False] * base_only + [True] * dvac_only,
                               [True] * both + [True] * base_only + [False] * dvac_only)["p_value"]
        pair.update(both=both, baseline_only=base_only, dvac_only=dvac_only, p_value=p, p_holm=p,
                    n_pairs=both + base_only + dvac_only)
        return R.headlines(run, summary)[0]

    holm = "Holm-adjusted over the run's 1 paired test p="
    assert verdict(10, 0, 12).endswith("(12 DVAC-only vs 0 baseline-only successes): significant at 0.05, DVAC better; "
                                       f"{holm}4.9e-04, significant.")
    assert verdict(10, 12, 0).endswith("(0 DVAC-only vs 12 baseline-only successes): significant at 0.05, "
                                       f"the baseline better; {holm}4.9e-04, significant.")
    assert verdict(10, 2, 3).endswith("(3 DVAC-only vs 2 baseline-only successes): not significant at 0.05; "
                                      f"{holm}1, not significant.")


def test_incomplete_run_report_says_what_is_missing(tmp_path: Path) -> None:
    run_dir = write_synthetic_run(tmp_path / "run", tasks=("t",), methods=METHODS, episodes_per_unit=3,
                                  chunk_size=8, max_steps=40)
    (run_dir / "episodes" / "t__clean__dvac-tau0.01.jsonl").unlink()
    path = run_dir / "episodes" / "t__clean__fixed-8.jsonl"
    path.write_text("".join(path.read_text().splitlines(keepends=True)[:1]))
    paths = R.build_report(run_dir)
    markdown = paths.markdown.read_text()
    assert "Incomplete run: 7 episodes finished of 12 planned" in markdown
    assert "| t | clean | dvac-tau0.01 | no episode file | 0 / 3 |" in markdown
    assert "| t | clean | fixed-8 | incomplete | 1 / 3 |" in markdown
    assert "dvac-tau0.01" not in json.dumps(json.loads(paths.summary.read_text())["rows"])


def test_nothing_reportable_raises(tmp_path: Path) -> None:
    run_dir = write_synthetic_run(tmp_path / "run", tasks=("t",), methods={"fixed-8": METHODS["fixed-8"]},
                                  episodes_per_unit=1, chunk_size=8, max_steps=40)
    for path in (run_dir / "episodes").glob("*.jsonl"):
        path.unlink()
    with pytest.raises(ValueError, match="nothing to report"):
        R.build_report(run_dir)
    with pytest.raises(FileNotFoundError):
        R.build_report(tmp_path / "absent")


def test_method_label() -> None:
    assert R.method_label(METHODS["dvac-alpha2"]) == "DVAC α=2"
    assert R.method_label(METHODS["dvac-tau0.01"]) == "DVAC τ=0.01"
    assert R.method_label(METHODS["fixed-8"], "fixed-8") == "fixed-8"
    assert R.method_label(METHODS["fixed-8"]) == "fixed-8"
    # Other strategy kinds are named by their method, else their kind (never as DVAC).
    assert R.method_label({"kind": "temporal-ensembling", "decay": 0.1}, "ensemble") == "ensemble"
    assert R.method_label({"kind": "temporal-ensembling", "decay": 0.1}) == "temporal-ensembling"


# --------------------------------------------------------------------------------------------------
# The cost frontier in the report, the label placement and the fixed plots
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def peer_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    methods = {k: DEFAULT_SYNTHETIC_METHODS[k] for k in ("fixed-1", "fixed-2", "fixed-4", "fixed-8", "fixed-16",
                                                         "dvac-alpha1", "dvac-alpha2", "dvac-tau0.01")}
    return write_synthetic_run(tmp_path_factory.mktemp("peers") / "run", tasks=("reach-v3",),
                               methods={**methods, **PEER_SYNTHETIC_METHODS}, episodes_per_unit=10, chunk_size=16,
                               max_steps=80, seed=2)


def _boxes(texts: list) -> list[tuple[float, float, float, float]]:
    """The labels' text boxes in pixels (an annotation's own extent would include its leader line)."""
    from matplotlib.text import Text

    fig = texts[0].figure
    fig.draw_without_rendering()  # an annotation's text is positioned at draw time
    renderer = fig.canvas.get_renderer()
    return [tuple(Text.get_window_extent(t, renderer).extents) for t in texts]


def _overlapping(boxes: list[tuple[float, float, float, float]]) -> list[tuple[int, int]]:
    return [(i, j) for i in range(len(boxes)) for j in range(i + 1, len(boxes))
            if boxes[i][0] < boxes[j][2] and boxes[j][0] < boxes[i][2] and boxes[i][1] < boxes[j][3]
            and boxes[j][1] < boxes[i][3]]


def test_place_labels_never_overlap_even_when_points_coincide() -> None:
    from dvac.bench.report.canvas import new_figure

    fig, axes = new_figure()
    ax = axes[0, 0]
    points = [(10.0, 0.5)] * 6 + [(10.5, 0.51), (11.0, 0.49), (40.0, 0.9), (41.0, 0.9), (100.0, 0.95)]
    ax.plot(*zip(*points, strict=True), "o")
    ax.set_xscale("log")
    ax.set_xlim(5, 120)
    ax.set_ylim(0, 1)
    labels = [f"method-{i}" for i in range(len(points))]
    texts = place_labels(ax, points, labels)
    assert [t.get_text() for t in texts] == labels
    assert [tuple(t.xy) for t in texts] == points  # each label still points at its own point
    boxes = _boxes(texts)
    assert not _overlapping(boxes)
    assert all(b[2] <= fig.bbox.x1 for b in boxes)  # the rightmost point's label turned left, not off the figure


def test_frontier_figure_labels_do_not_overlap(peer_run: Path) -> None:
    run = A.load_run(peer_run)
    summary = A.summarize(run, resamples=200)
    (case,) = summary["frontier"]["cases"]
    fig, texts = frontier_figure(run, summary, case)
    rows = [r for r in summary["rows"]]
    assert len(texts) == 4 * len(rows)  # every method labelled in each of the four panels
    by_axes: dict[int, list] = {}
    for t in texts:
        by_axes.setdefault(id(t.axes), []).append(t)
    assert len(by_axes) == 4
    for group in by_axes.values():
        assert not _overlapping(_boxes(group))
    # Fixed horizons are labelled by N, every other method by its number in the key.
    assert {"N=1", "N=2", "N=4", "N=8", "N=16"} <= {t.get_text() for t in texts}
    key = next(t.get_text() for t in fig.texts + [tx for ax in fig.axes for tx in ax.texts] if "key" in t.get_text())
    assert "oracle-phase: gap" in key and "random-2-8: gap" in key


def test_report_with_peers_has_null_gaps_and_an_oracle_verdict(peer_run: Path) -> None:
    paths = R.build_report(peer_run)
    summary = json.loads(paths.summary.read_text())
    markdown = paths.markdown.read_text()
    rows = {r["method"]: r for r in summary["rows"]}
    assert rows["dvac-alpha2"]["null_gap"] is not None and rows["random-2-8"]["null_gap"] is None
    assert "Null model: random-1-4, random-2-8, random-6-16." in markdown
    line = next(h for h in R.headlines(A.load_run(peer_run), summary) if ", cost frontier (" in h)
    assert "Null model (the random-length curve at the method's own mean N_exec): " in line
    oracle = rows["oracle-phase"]
    assert f"Oracle: oracle-phase {fmt_gap(oracle['frontier_gap'], oracle['frontier_gap_ci95'])}" in line
    if ci_side(oracle["frontier_gap_ci95"]) > 0:
        assert "headroom found (CI above zero)" in line
    else:
        assert "no headroom found" in line
    # The deployable verdict names exactly the methods whose CI lies above zero.
    deployable = [r for r in summary["rows"] if r["kind"] not in ("fixed", "oracle-phase")]
    above = [r["method"] for r in deployable if ci_side(r["frontier_gap_ci95"]) > 0]
    assert ("none beats the frontier" in line) == (not above)
    row_line = next(x for x in markdown.splitlines() if x.startswith("| dvac-alpha2 | dvac |"))
    assert fmt_gap(rows["dvac-alpha2"]["null_gap"], rows["dvac-alpha2"]["null_gap_ci95"]) in row_line
    assert "frontier_reach-v3__clean.png" in markdown


def test_prefix_max_and_crossing_by_hand() -> None:
    variance = np.array([[1.0, 2.0, 5.0, 3.0], [1.0, 1.0, 1.0, 1.0], [9.0, 1.0, 1.0, 1.0]])
    prefix, first, value = F.prefix_max_and_crossing(variance, np.array([2, 4, 1]), np.array([4.0, 4.0, np.nan]))
    assert prefix.tolist() == [2.0, 1.0, 9.0]  # max over the first n_exec entries
    assert first.tolist() == [2, -1, -1]  # V(2) = 5 > 4 first; no crossing; no tau (a fixed horizon)
    assert value[0] == 5.0 and np.isnan(value[1:]).all()


def test_timeline_plots_what_the_rule_compares_with_the_legend_off_the_data(tmp_path: Path) -> None:
    run_dir = write_synthetic_run(tmp_path / "run", tasks=("t",), methods={"dvac-alpha2": METHODS["dvac-alpha2"]},
                                  episodes_per_unit=3, chunk_size=8, max_steps=60, seed=1)
    run = A.load_run(run_dir)
    fig = F.timeline_figure(run, "t")
    top = fig.axes[0]
    ep = F._timeline_episode(run, "t")
    prefix, first, _ = F.prefix_max_and_crossing(ep.variance, ep.n_exec, ep.tau)
    (segments,) = [c for c in top.collections if c.get_label() == "max V(k) over the executed prefix"]
    assert np.allclose([seg[0][1] for seg in segments.get_segments()], prefix)
    assert "shaded = OPERATING" in top.get_title() and ep.operating.any()
    spans = [p for p in top.patches if p.get_label() == "OPERATING"]
    assert len(spans) == 1  # one legend entry; the other segments are shaded unlabelled
    fig.draw_without_rendering()
    renderer = fig.canvas.get_renderer()
    legend = top.get_legend().get_window_extent(renderer)
    assert legend.x0 >= top.get_window_extent(renderer).x1  # right of the axes, not on the data
    assert {t.get_text() for t in top.get_legend().get_texts()} >= {"OPERATING", "tau (the threshold on V(k))",
                                                                     "first V(k) > tau (at step + k)"}


def test_empty_panels_say_no_data(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    marked: list[str] = []
    original = F.no_data
    monkeypatch.setattr(F, "no_data", lambda ax, why="no data": (marked.append(why), original(ax, why)))
    degenerate = {"mode": "tau", "value": 1.0, "label": "tau=1", "per_task": {"t": {"r": None, "p": None}},
                  "pooled": {"r": None, "p": None, "reason": "only one phase class"}}
    F._fig_sweep([degenerate, {**degenerate, "value": 10.0}], "tau", tmp_path / "a.png")
    assert marked == ["no data (only one phase class)"] * 2  # both panels
    marked.clear()
    F._fig_sweep([], "alpha", tmp_path / "b.png")
    assert marked == ["no data", "no data"]
    marked.clear()
    F._fig_future({"pooled": {"k": [0, 1], "r_phase": [None, None], "r_change": [None, None]}, "per_task": {}},
                  tmp_path / "c.png")
    assert marked == ["no data"]


def test_every_training_seed_is_analysed_and_reported(tmp_path: Path) -> None:
    """A run with two training seeds: each seed's units load, summarise and report, per seed and pooled."""
    run_dir = write_synthetic_run(tmp_path / "run", tasks=("t",), methods=METHODS, episodes_per_unit=4,
                                  chunk_size=8, max_steps=40, train_seeds=(0, 1))
    assert (run_dir / "episodes" / "t__clean__fixed-8__s1.jsonl").is_file()
    run = A.load_run(run_dir)
    assert run.complete and not run.notes and run.train_seeds == [0, 1]
    assert len(run.all_episodes) == 2 * len(METHODS) * 4
    paths = R.build_report(run_dir)
    summary = json.loads(paths.summary.read_text())
    assert summary["train_seeds"] == [0, 1]
    assert sorted((r["method"], r["train_seed"], r["episodes"]) for r in summary["rows"]) == sorted(
        (m, s, 4) for m in METHODS for s in (0, 1))
    assert [(c["task"], c["train_seed"]) for c in summary["frontier"]["cases"]] == [("t", 0), ("t", 1)]
    pooled = {r["method"]: r for r in summary["pooled_over_train_seeds"]}
    assert set(pooled) == set(METHODS)
    for method, row in pooled.items():
        per_seed = [r for r in summary["rows"] if r["method"] == method]
        assert row["episodes"] == 8 and row["train_seeds"] == [0, 1]
        successes = sum(round(r["success_rate"] * r["episodes"]) for r in per_seed)
        assert row["success_rate"] == pytest.approx(successes / 8)
    # Per seed, the gaps pooled over that seed's cases (one task here: each is that case's own gap).
    by_seed = summary["frontier"]["pooled_by_train_seed"]
    assert [entry["train_seed"] for entry in by_seed] == [0, 1]
    for entry in by_seed:
        for p in entry["pooled"]:
            (row,) = [r for r in summary["rows"] if (r["method"], r["train_seed"]) == (p["method"], entry["train_seed"])]
            gap = p["frontier"]["calls"]
            assert (gap is None and row["frontier_gap"] is None) or gap["gap"] == pytest.approx(row["frontier_gap"])
    markdown = paths.markdown.read_text()
    assert "Complete run: all 32 planned episodes finished." in markdown
    assert "Pooled frontier gaps per training seed" in markdown and "| survives every seed |" in markdown
    assert "t / clean / train seed 1" in markdown and "Pooled over the training seeds [0, 1]" in markdown
    assert (run_dir / "figures" / "frontier_t__clean__s1.png").is_file()


def test_a_case_made_from_two_checkpoints_is_refused(tmp_path: Path) -> None:
    run_dir = write_synthetic_run(tmp_path / "run", tasks=("t",), methods=METHODS, episodes_per_unit=2,
                                  chunk_size=8, max_steps=40)
    for name, weights in (("fixed-4", "a" * 64), ("fixed-8", "b" * 64)):
        path = run_dir / "episodes" / f"t__clean__{name}.jsonl"
        records = [json.loads(line) for line in path.read_text().splitlines()]
        path.write_text("".join(json.dumps({**r, "fingerprint": {"weights_sha256": weights, "train_seed": 0}}) + "\n"
                                for r in records))
    with pytest.raises(ValueError, match=r"mixes checkpoints: t__clean__fixed-4.jsonl was made with weights "
                                         r"aaaaaaaaaaaa\.\.\., t__clean__fixed-8.jsonl with bbbbbbbbbbbb"):
        A.load_run(run_dir)


def test_a_gap_survives_only_where_every_seeds_ci_excludes_0_on_one_side() -> None:
    from dvac.bench.report.frontier_blocks import _survives

    def gap(lo, hi):
        return {"gap": (lo + hi) / 2, "ci95": [lo, hi]}

    assert _survives([gap(0.01, 0.2), gap(0.02, 0.1)]) == "yes, above 0"
    assert _survives([gap(-0.2, -0.01), gap(-0.1, -0.02)]) == "yes, below 0"
    assert _survives([gap(0.01, 0.2), gap(-0.01, 0.1)]) == "no"
    assert _survives([gap(0.01, 0.2), gap(-0.2, -0.1)]) == "no"
    assert _survives([gap(0.01, 0.2), None]) == "–"
