"""The paper-table runner end to end on one query of one scene (shipped checkpoint, no study
checkpoints): every row measured, files written, quantities in their ranges."""
import csv
import json

from flowmp.bench.paper_tables import run_tables


def test_tables_run_end_to_end_on_a_tiny_case(tmp_path):
    md = run_tables(tmp_path, quick=True, queries=1, seed=2026, scenes=["simple2d"], studies_dir=tmp_path / "none")
    text = md.read_text()
    assert "Speed ratios" in text and "against L" in text and "network evaluations" in text
    with open(tmp_path / "tables.csv") as f:
        rows = list(csv.DictReader(f))
    methods = {r["method"] for r in rows}
    assert any(m.startswith("FlowMP linear") and " guided" in m and "+ polish" in m for m in methods)
    assert any(m.startswith("FlowMP linear") and "prior only" in m for m in methods)
    assert {"Stoch-GPMP 100 it", "OMPL RRT-Connect + simplify + smoothing"} <= methods
    for r in rows:
        assert 0.0 <= float(r["success"]) <= 1.0 and float(r["time_mean_ms"]) > 0
        assert len(json.loads(r["integration_error_final"])) == 2
    # simple2d is open: the shipped model with its polish solves the query
    ours = next(r for r in rows if " guided" in r["method"] and r["method"].startswith("FlowMP linear") and "+ polish" in r["method"])
    assert float(ours["success"]) == 1.0 and float(ours["homotopy_classes"]) >= 1
    with open(tmp_path / "lengths.csv") as f:
        assert {int(r["length"]) for r in csv.DictReader(f)} == {64, 256}
    assert "| simple2d | FlowMP linear recommended (H=64, fit at L)" in text and "| 256 | " in text.split("time / time at L = 64")[1]
    for png in ("tables_success_time.png", "latency_vs_length.png", "nfe.png"):
        assert (tmp_path / png).stat().st_size > 1000
    # a later run over other scenes keeps these rows (read back from the CSV files)
    from flowmp.bench.tables_report import previous_rows

    kept, kept_lengths, kept_nfe = previous_rows(tmp_path, {"simple2d"})
    assert [r.method for r in kept] == [r["method"] for r in rows]
    assert kept[0].integration_error_final == json.loads(rows[0]["integration_error_final"])
    assert len(kept_lengths) == 2 and all(isinstance(r["evaluations"], int) for r in kept_nfe)
    assert previous_rows(tmp_path, {"maze2d"}) == ([], [], [])
    # --table-parts: only the length study reruns; the main rows stay, and both runs are named
    run_tables(tmp_path, quick=True, queries=1, seed=2026, scenes=["simple2d"], studies_dir=tmp_path / "none",
               parts=("lengths",))
    with open(tmp_path / "tables.csv") as f:
        assert [r["method"] for r in csv.DictReader(f)] == [r["method"] for r in rows]
    runs = json.loads((tmp_path / "tables_runs.json").read_text())
    assert [r["command"].endswith("--table-parts lengths") for r in runs] == [False, True]
    assert "--table-parts lengths" in (tmp_path / "tables.md").read_text()
