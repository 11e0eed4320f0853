"""README is for users: its results are the committed outputs, and what it links to exists."""

import re
import subprocess
import sys

from conftest import ROOT


def test_the_results_table_is_what_the_committed_metrics_say():
    proc = subprocess.run([sys.executable, "tools/readme_results.py", "--check"], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_the_design_pages_registry_tables_are_the_registries():
    proc = subprocess.run([sys.executable, "tools/registry_docs.py", "--check"], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_every_file_readme_and_docs_link_to_exists():
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        links = re.findall(r"\]\(([^)#\s]+)\)", page.read_text())
        local = [link for link in links if "://" not in link]
        assert local or page.name != "README.md"
        missing = [link for link in local if not (page.parent / link).exists()]
        assert not missing, f"{page.name} links to missing files: {missing}"


def test_the_performance_page_quotes_the_committed_cold_run():
    proc = subprocess.run([sys.executable, "tools/performance_numbers.py", "--check"], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_readme_is_read_in_five_minutes():
    """<= 200 lines, and the terms it uses are defined before its results."""
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    results = text.index("## Results of the default")
    for term in ("**headline**", "**replicate**", "**fresh conditions**", "`stack_state`", "**random twin**"):
        assert -1 < text.find(term) < results, term
