"""The measured reports in docs/ and the README's results table: a report with a summary names the
commit and LEARNER_VERSION it was generated at; the README's table is the one `htnlift bench
results` makes from the summaries, not a copy by hand, and names each report's commit; a report
with no summary (older than the provenance) is a stale row, never a current figure (`bench results
--check` lists it, and the reports whose measured code or LEARNER_VERSION changed since); a summary
that is not one is refused with a clear error."""

from __future__ import annotations

import json

import pytest

from htnlift.evaluation import reports
from htnlift.learner.pipeline import LEARNER_VERSION

from .helpers import PROJECT_ROOT, run_cli

DOCS = PROJECT_ROOT / "docs"


def test_every_summarized_report_names_its_commit_and_learner_version():
    summarized = [p for p in reports.report_files(DOCS) if p not in reports.unsummarized(DOCS)]
    assert len(summarized) >= 4
    for path in summarized:
        prov = reports.read_summary(reports.summary_path(path))["provenance"]
        line = f"Generated at commit `{prov['commit']}`"
        assert line in path.read_text() and f"LEARNER_VERSION {prov['learner_version']}," in path.read_text(), (
            f"{path.name} does not name the commit and LEARNER_VERSION it was generated at"
        )


def test_the_readme_results_table_is_made_from_the_reports():
    readme = PROJECT_ROOT / "README.md"
    assert reports.update_readme(readme, DOCS, check=True), "README's results differ: run `htnlift bench results`"
    table = reports.results_table(DOCS, PROJECT_ROOT)
    rows = sum(len(reports.read_summary(p)["headline"]) for p, _ in reports.summaries(DOCS))
    unknown_age = reports.unsummarized(DOCS)
    assert rows >= 1 and rows + len(unknown_age) >= 10  # every area of the README has a line
    assert table.count("\n") == rows + len(unknown_age) + 1  # a line per row, under the header
    p = run_cli(["bench", "results", "--check", "--readme", str(readme)], 60)
    assert p.returncode == 0, p.stdout + p.stderr
    for report in unknown_age:  # named stale in the table and by --check, never quoted as current
        rel = report.relative_to(PROJECT_ROOT).as_posix()
        assert f"[{rel}]({rel}), no summary" in table and f"stale: {rel}: no summary" in p.stdout


def test_a_report_without_a_summary_is_listed_as_stale(tmp_path):
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "old.md").write_text("# Old: a figure of unknown age\n\n| a |\n")
    (docs / "configuration.md").write_text("# Configuration\n")  # a manual page: not a report
    (docs / "eval").mkdir()  # an eval folder from before provenance: its summary.json has figures only
    (docs / "eval" / "report.md").write_text("# Eval: old\n")
    (docs / "eval" / "summary.json").write_text(json.dumps({"episodes": 3, "success_rate": 0.5}))
    table = reports.results_table(docs, tmp_path)
    assert "| Old: a figure of unknown age | stale: no summary, of unknown age |" in table
    assert "| Eval: old | stale: no summary" in table and "onfiguration" not in table
    assert reports.stale_reports(docs, tmp_path) == [
        "docs/eval/report.md: no summary (generated before reports recorded their commit)",
        "docs/old.md: no summary (generated before reports recorded their commit)",
    ]


def test_a_report_is_published_with_its_provenance_and_headline(tmp_path):
    out = tmp_path / "docs" / "thing.md"
    lines = ["# A thing", "", "Regenerate with `htnlift bench thing` (took 3 s).", "", "| a | b |"]
    headline = reports.Headline("thing: measured", "42% of things", "valid_seen (3 things)")
    prov = reports.publish(out, lines, [headline], figure=0.42)
    text = out.read_text().splitlines()
    assert text[:5] == [*lines[:3], "", prov.line()] and text[-1] == "| a | b |"
    assert prov.learner_version == LEARNER_VERSION and prov.commit != ""
    body = reports.read_summary(tmp_path / "docs" / "thing.summary.json")
    assert body["headline"] == [
        {"area": "thing: measured", "result": "42% of things", "split": "valid_seen (3 things)"}
    ]
    assert body["figure"] == 0.42 and body["report"] == "thing.md"
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\n{reports.BEGIN}\nold\n{reports.END}\n\nafter\n")
    assert not reports.update_readme(readme, tmp_path / "docs", check=True)
    reports.update_readme(readme, tmp_path / "docs")
    new = readme.read_text()
    assert "| thing: measured | 42% of things | valid_seen (3 things) | [docs/thing.md](docs/thing.md) at" in new
    assert "old" not in new and new.endswith("after\n")
    assert reports.update_readme(readme, tmp_path / "docs", check=True)


@pytest.mark.parametrize(
    "body",
    [
        b"not json",
        json.dumps({"headline": []}).encode(),
        json.dumps({"provenance": {}, "headline": [{"area": "a", "result": 3, "split": "s"}]}).encode(),
        json.dumps({"provenance": [], "headline": []}).encode(),
        b"[" * 10 + b" " * (reports.MAX_SUMMARY_BYTES + 1),
    ],
    ids=["not-json", "no-provenance", "bad-row", "provenance-not-a-map", "too-large"],
)
def test_a_malformed_summary_is_refused_clearly(tmp_path, body):
    path = tmp_path / "x.summary.json"
    path.write_bytes(body)
    with pytest.raises(ValueError, match=str(path)):
        reports.read_summary(path)


def test_a_readme_without_the_results_block_is_refused(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("# no block\n")
    with pytest.raises(ValueError, match="no results block"):
        reports.update_readme(readme, tmp_path)
