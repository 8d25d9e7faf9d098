"""The Table II tables written into the README and ``docs/results.md`` are the sweep's reports.

The paper protocol's table is copied into the docs from ``docs/table2/table2.csv``; the tuned
protocol's is written by ``sota-check/tuned_tables.py`` from ``docs/table2/tuned/table2.csv``
(mixed attack) and ``docs/table2/tuned/strongest/table2.csv``. Every cell must match its CSV row to
the printed precision, the paper's values must be :data:`PAPER_TABLE2`'s, a cell that reads
"not run" must have no row, and the bold f must be the lowest.

The per-run table of ``docs/table2/tuned/README.md`` must be the records under
``docs/table2/tuned/runs/``: one row per record, each figure its record's.
"""
import json
import re
from pathlib import Path

import pytest

from test_recipes import load_module
from rgcrl_trl.sweep.pool import LABELS, PAPER_TABLE2, read_csv

ROOT = Path(__file__).resolve().parents[1]
TASKS = ("Reach", "Push", "PickAndPlace")
NUMBER = r"(\d+\.\d+)(?: ± (\d+\.\d+))?"
CELL = re.compile(rf"^(?P<ours>not run(?: yet)?|{NUMBER}(?: / {NUMBER})?) \({NUMBER}\)$")


def section_table(path: Path, heading: str) -> list[list[str]]:
    """The cells of the first markdown table under ``heading``, header and rule dropped."""
    lines = path.read_text().splitlines()
    start = lines.index(heading)
    rows = []
    for line in lines[start + 1:]:
        if line.startswith("## "):
            break
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif rows:
            break
    assert rows, f"no table under {heading!r} in {path}"
    assert rows[0][2:] == [LABELS[m] for m in LABELS], rows[0]
    return rows[2:]


def parse_cell(cell: str) -> dict:
    """``{bold, run, ours: [(mean, std|None), ...], paper: (mean, std|None)}`` of one cell."""
    bold = cell.startswith("**")
    match = CELL.match(cell.replace("**", ""))
    assert match, f"unreadable cell {cell!r}"
    g = match.groups()
    pair = lambda m, s: (float(m), None if s is None else float(s))
    ours = [] if g[0].startswith("not run") else [pair(g[1], g[2])]
    if g[3] is not None:
        ours.append(pair(g[3], g[4]))
    return {"bold": bold, "run": bool(ours), "ours": ours, "paper": pair(g[5], g[6])}


def by_task_metric(rows: list[list[str]]) -> dict:
    """``{(task, metric): {method: cell}}``; a blank task cell continues the row above."""
    out, task = {}, None
    for row in rows:
        task = row[0] or task
        out[(task, row[1].lower())] = dict(zip(LABELS, row[2:]))
    return out


def read_report(path: Path) -> dict:
    return {(r["task"], r["method"]): r for r in read_csv(path)}


def fmt(x) -> str:
    return f"{float(x):.3f}"


def check_table(table: dict, reports: list[dict], with_std: bool):
    """Every cell against its reports (mixed first, then ``strongest`` where given)."""
    assert {t for t, _ in table} == set(TASKS)
    for (task, metric), cells in table.items():
        if metric == "seeds":
            for method, cell in cells.items():
                row = reports[0].get((task, method))
                assert cell == (str(row["seeds"]) if row else "0"), (task, method, cell)
            continue
        key = {"success": "success", "f": "robustness"}[metric]
        parsed = {m: parse_cell(c) for m, c in cells.items()}
        for method, p in parsed.items():
            where = (task, metric, method)
            paper_mean, paper_std = PAPER_TABLE2[(task, method)][key]
            assert fmt(p["paper"][0]) == fmt(paper_mean), where
            if with_std:
                assert fmt(p["paper"][1]) == fmt(paper_std), where
            rows = [r.get((task, method)) for r in reports]
            assert p["run"] == (rows[0] is not None), where
            if not p["run"]:
                continue
            assert len(p["ours"]) == len(reports), where
            for (mean, std), row in zip(p["ours"], rows):
                assert row is not None, where
                assert fmt(mean) == fmt(row[key]), (where, mean, row[key])
                if with_std:
                    assert fmt(std) == fmt(row[f"{key}_std"]), (where, std)
        means = {m: p["ours"][0][0] for m, p in parsed.items() if p["run"]}
        bold = {m for m, p in parsed.items() if p["bold"]}
        if metric == "f":
            assert bold == {m for m, v in means.items() if v == min(means.values())}, (task, bold)
        else:
            assert all(means[m] == max(means.values()) for m in bold), (task, bold)


PAPER = ROOT / "docs/table2/table2.csv"
TUNED = [ROOT / "docs/table2/tuned/table2.csv", ROOT / "docs/table2/tuned/strongest/table2.csv"]


@pytest.mark.parametrize("doc,heading,with_std", [
    ("README.md", "## Results: Table II (paper protocol)", False),
    ("docs/results.md", "## Table II (paper protocol)", True),
])
def test_paper_protocol_table_is_the_report(doc, heading, with_std):
    table = by_task_metric(section_table(ROOT / doc, heading))
    check_table(table, [read_report(PAPER)], with_std)


def test_tuned_protocol_tables_are_the_reports_and_agree():
    readme = section_table(ROOT / "README.md", "## Table II (tuned protocol)")
    results = section_table(ROOT / "docs/results.md", "## Table II (tuned protocol)")
    assert readme == results
    check_table(by_task_metric(readme), [read_report(p) for p in TUNED], with_std=False)


def test_a_wrong_cell_is_caught():
    table = by_task_metric(section_table(ROOT / "README.md", "## Table II (tuned protocol)"))
    reports = [read_report(p) for p in TUNED]
    cells = table[("Reach", "f")]
    cells["td3_her"] = cells["td3_her"].replace("0.0", "0.9", 1)
    with pytest.raises(AssertionError):
        check_table(table, reports, with_std=False)


RECORDS = ROOT / "docs/table2/tuned/runs"
RUN_ROW = re.compile(
    r"^\| `(?P<run>\w+_s\d+)` \| `(?P<commit>[0-9a-f]+)` \| (?P<clean>\d\.\d\d) \| "
    r"(?P<s1>\d\.\d\d) / (?P<f1>\d\.\d{4}) \| (?:(?P<st_s>\d\.\d\d) / (?P<st_f>\d\.\d{4})|-) \| "
    r"(?P<s16>\d\.\d\d) / (?P<f16>\d\.\d{3}) \|$")


def run_rows(path: Path) -> dict:
    """``{run: match}`` of the per-run table (the one whose header starts ``| run | commit |``)."""
    lines = path.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| run | commit |"))
    rows = {}
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        match = RUN_ROW.match(line)
        assert match, f"unreadable row {line!r}"
        rows[match["run"]] = match
    return rows


def check_run_row(row, record: Path) -> None:
    """One row against its record, to the printed precision."""
    def at(evaluation, scale):
        return next(a for a in evaluation["attacked"] if a["scale"] == scale)

    def close(text, value):
        return abs(float(text) - value) <= 0.5 * 10 ** -len(text.split(".")[1]) + 1e-9

    mixed = json.loads((record / "eval_mixed.json").read_text())
    assert row["commit"] == json.loads((record / "summary.json").read_text())["commit"]
    assert close(row["clean"], mixed["clean"]["success_rate"]), row["run"]
    for scale, s, f in ((1.0, "s1", "f1"), (16.0, "s16", "f16")):
        assert close(row[s], at(mixed, scale)["success_rate"]), (row["run"], scale)
        assert close(row[f], at(mixed, scale)["robustness"]), (row["run"], scale)
    strongest = record / "eval_strongest.json"
    assert (row["st_s"] is not None) == strongest.exists(), row["run"]
    if strongest.exists():
        one = at(json.loads(strongest.read_text()), 1.0)
        assert close(row["st_s"], one["success_rate"]), row["run"]
        assert close(row["st_f"], one["robustness"]), row["run"]


def test_tuned_per_run_table_is_the_records():
    rows = run_rows(ROOT / "docs/table2/tuned/README.md")
    assert sorted(rows) == sorted(d.name for d in RECORDS.iterdir() if d.is_dir())
    for run, row in rows.items():
        check_run_row(row, RECORDS / run)


def test_a_wrong_run_row_is_caught():
    run, row = next(iter(run_rows(ROOT / "docs/table2/tuned/README.md").items()))
    wrong = f"/ {float(row['f1']) + 0.001:.4f} |"
    line = row.string.replace(f"/ {row['f1']} |", wrong, 1)
    assert wrong in line
    with pytest.raises(AssertionError):
        check_run_row(RUN_ROW.match(line), RECORDS / run)


def test_the_table_script_writes_what_the_docs_hold():
    tables = load_module(ROOT / "sota-check/tuned_tables.py")
    for doc, text in tables.updated_docs(ROOT).items():
        assert doc.read_text() == text, f"{doc} is not what sota-check/tuned_tables.py writes"


def test_the_table_script_refuses_a_run_not_tested_under_strongest():
    tables = load_module(ROOT / "sota-check/tuned_tables.py")
    mixed, strongest = (read_csv(ROOT / r) for r in tables.REPORTS)
    dropped = [r for r in strongest if (r["task"], r["method"]) != ("Push", "rgcrl")]
    with pytest.raises(ValueError, match="Push.*rgcrl.*strongest"):
        tables.table2(mixed, dropped)


def test_the_speed_table_reads_each_1m_records_curve(tmp_path):
    tables = load_module(ROOT / "sota-check/tuned_tables.py")
    curve = [{"epoch": 2 * (i + 1), "env_steps": 5000 * (i + 1),
              "eval/success_rate": 1.0 if i >= 60 else 0.5} for i in range(100)]
    for run in ("rgcrl_Push_s1", "rgcrl_Reach_s0", "td3_her_Push_s0"):
        (tmp_path / run).mkdir()
        (tmp_path / run / "summary.json").write_text(json.dumps({"curve": curve}))
    lines = tables.speed_table(tmp_path)
    assert lines[0] == tables.SPEED_HEADER
    # Reach is left out; TD3-HER before RGCRL (the table's method order); the tests from
    # 305 k are 1.0, so the first 10 epochs at mean 1.0 end at 325 k
    assert lines[2:] == [
        "| `td3_her_Push_s0` | 0.50 / 0.50 / 0.50 / 1.00 / 1.00 / - | 325 k |",
        "| `rgcrl_Push_s1` | 0.50 / 0.50 / 0.50 / 1.00 / 1.00 / - | 325 k |"]
