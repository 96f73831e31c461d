"""examples/quickstart.py runs as it is (the library's first page): a tiny hopper's fill,
three avalanches, their table and a figure."""
import os
import subprocess
import sys
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "quickstart.py"


def test_the_quickstart_runs(tmp_path):
    env = dict(os.environ, NUMBA_NUM_THREADS="1", MPLBACKEND="Agg")
    r = subprocess.run([sys.executable, str(EXAMPLE), str(tmp_path / "qs")], env=env,
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "fill: settled True" in r.stdout
    assert (tmp_path / "qs" / "sizes.png").stat().st_size > 0
    assert (tmp_path / "qs" / "results.sqlite").is_file()
    assert len(EXAMPLE.read_text().splitlines()) <= 30
