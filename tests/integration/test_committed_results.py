"""The committed reproduction (docs/results/reproduce-push/) is what `pbrl report` makes of the committed
database: the README's numbers are regenerated from the data, not typed in."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
RESULTS = Path("docs") / "results" / "reproduce-push"
BIN = Path(sys.executable).parent


def test_pbrl_report_on_the_committed_database_regenerates_the_committed_summary(tmp_path):
    database = ROOT / RESULTS / "pbrl.db"
    before = database.read_bytes()
    # Run from the repository root with the relative path, as README says: the page names its source.
    result = subprocess.run([BIN / "pbrl", "report", "--db", str(RESULTS / "pbrl.db"), "--experiment",
                             "reproduce-push", "--out", str(tmp_path)], capture_output=True, text=True,
                            timeout=300, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "summary.md").read_text() == (ROOT / RESULTS / "summary.md").read_text()
    for figure in tmp_path.glob("*.png"):
        assert (ROOT / RESULTS / figure.name).is_file(), f"{figure.name} is not committed"
    assert database.read_bytes() == before  # the report left the committed data as it was
