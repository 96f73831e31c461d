"""A wheel installed outside the checkout runs: the run configs and study presets are
package data. The wheel is built from this checkout (no build isolation: setuptools and
wheel come from the test extra), installed without dependencies into a folder of its own
(they come from this environment), and run from another folder."""
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_a_wheel_installed_elsewhere_reads_its_presets(tmp_path):
    import shutil

    wheels, site, work = tmp_path / "wheels", tmp_path / "site", tmp_path / "elsewhere"
    work.mkdir()
    # built from a copy of the sources (an in-tree build/ could carry files since removed)
    proj = tmp_path / "proj"
    shutil.copytree(ROOT / "src", proj / "src",
                    ignore=shutil.ignore_patterns("__pycache__", "*.egg-info", "*.nbi", "*.nbc"))
    for f in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / f, proj / f)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    r = subprocess.run(pip + ["wheel", "--no-deps", "--no-build-isolation", "-w", str(wheels),
                              str(proj)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    (whl,) = wheels.glob("hopperjam-*.whl")
    r = subprocess.run(pip + ["install", "--no-deps", "--target", str(site), str(whl)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    env = dict(os.environ, PYTHONPATH=str(site))
    code = ("import hopperjam, pathlib, sys; "
            f"assert pathlib.Path(hopperjam.__file__).is_relative_to({str(site)!r}), "
            "hopperjam.__file__; "
            "from hopperjam.studies import load_study, preset_path, PRESETS; "
            "[load_study(preset_path(n)) for n in PRESETS]; "
            "hopperjam.load_config(hopperjam.studies.configs_dir() / 'quick.toml'); "
            "from hopperjam.cli import main; sys.exit(main(['presets', 'quick']))")
    r = subprocess.run([sys.executable, "-c", code], cwd=work, env=env, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith('# hopperjam study "quick"') and "[[series]]" in r.stdout
    assert not any(work.iterdir())  # it wrote nothing where it ran
