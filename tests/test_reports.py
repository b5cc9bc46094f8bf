"""The measured reports in docs/ and the README's results table: every report names the commit
and LEARNER_VERSION it was generated at and has a summary beside it; the README's table is the
one `htnlift bench results` makes from those summaries, not a copy by hand, and names each
report's commit (`bench results --check` also lists the reports whose measured code or
LEARNER_VERSION changed since); a summary that is not one is refused with a clear error."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from htnlift.evaluation import reports
from htnlift.learner.pipeline import LEARNER_VERSION

from .helpers import PROJECT_ROOT, run_cli

DOCS = PROJECT_ROOT / "docs"
NOT_REPORTS = {"configuration.md"}  # a manual page, not a measurement


def report_files() -> list[Path]:
    tops = [p for p in DOCS.glob("*.md") if p.name not in NOT_REPORTS]
    return sorted([*tops, *DOCS.glob("*/report.md")])


def test_every_report_names_its_commit_and_learner_version_and_has_a_summary():
    missing = [str(p.relative_to(PROJECT_ROOT)) for p in report_files() if not reports.summary_path(p).is_file()]
    assert missing == [], f"reports without a summary (regenerate them with their command): {missing}"
    for path in report_files():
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
    assert rows >= 10 and table.count("\n") == rows + 1  # a line per headline row, under the header
    p = run_cli(["bench", "results", "--check", "--readme", str(readme)], 60)
    assert p.returncode == 0, p.stdout + p.stderr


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
