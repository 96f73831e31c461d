"""Config validation: one-line errors naming the field; the shipped configs load."""
from pathlib import Path

import pytest

from hopperjam.config import (Config, ConfigError, config_markdown, dt_bound_for, load_config,
                              loads_config)
from hopperjam.engines.cpu import ContactParams, dt_bound

ROOT = Path(__file__).resolve().parents[1]

BASE = """
[hopper]
width = 30
wall_height = 36
D = 4
n_orifices = 2
w = 6

[fill]
height = 20
"""


def _with(section, line, base=BASE):
    if f"[{section}]" in base:
        return base.replace(f"[{section}]", f"[{section}]\n{line}", 1)
    return base + f"\n[{section}]\n{line}\n"


def _error(text):
    with pytest.raises(ConfigError) as ei:
        loads_config(text, "t.toml")
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith("config error: ")
    return ei.value, msg


def test_defaults_are_the_paper():
    c = loads_config(BASE)
    p = c.contact_params()
    assert p == ContactParams()
    assert c.grains.p == 0.15 and c.grains.mass_convention == "disc"
    assert c.fill.ke_threshold == 1e-8
    assert c.density == pytest.approx(4.0 / (3.141592653589793 * (1 + 0.15 ** 2 / 3)))


@pytest.mark.parametrize("section,line,field,needle", [
    ("contact", "mu = 1.5", "contact.mu", "contact.mu = 1.5: must be <= 1"),
    ("contact", "kn = 'abc'", "contact.kn", "contact.kn = 'abc': must be a number"),
    ("contact", "kn = -1.0", "contact.kn", "contact.kn = -1: must be > 0"),
    ("contact", "dt = true", "contact.dt", "contact.dt = true: must be a number"),
    ("contact", "dt = 1e-300", "contact.dt", "contact.dt = 1e-300: must be >= 1e-9"),
    ("run", "seed = 100000000000000000000", "run.seed",
     "run.seed = 100000000000000000000: must be <= 9223372036854775807"),
    ("hopper", "foo = 1", "hopper.foo", "hopper.foo: unknown key"),
    ("grains", "p = 0.5", "grains.p", "grains.p = 0.5: must be < 0.5"),
    ("grains", "mass_convention = 'sphere'", "grains.mass_convention",
     "grains.mass_convention = 'sphere': must be one of"),
    ("fill", "seed = 1.5", "fill.seed", "fill.seed = 1.5: must be an integer"),
    ("fill", "ke_threshold = nan", "fill.ke_threshold", "fill.ke_threshold = nan: must be a finite"),
    ("engine", "threads = 0", "engine.threads", "engine.threads = 0: must be >= 1"),
    ("engine", "kind = 'gpu'", "engine.kind", "engine.kind = 'gpu': must be one of"),
    ("engine", "replicas = 0", "engine.replicas", "engine.replicas = 0: must be >= 1"),
    ("engine", "replicas = 4", "engine.replicas",
     "engine.replicas = 4: must be 1 unless engine.kind = \"cuda\""),
    ("output", "gsd_every = -1", "output.gsd_every", "output.gsd_every = -1: must be > 0"),
    ("wrong", "x = 1", "wrong", "wrong: unknown key"),
])
def test_bad_values_name_the_field(section, line, field, needle):
    err, msg = _error(_with(section, line))
    assert err.field == field
    assert needle in msg
    assert "t.toml" in msg


def test_list_item_and_missing_key():
    err, msg = _error(_with("hopper", "centers = [10.0, 'a']"))
    assert err.field == "hopper.centers[1]" and "must be a number" in msg
    err, msg = _error(BASE.replace("D = 4\n", ""))
    assert err.field == "hopper.D" and "required key missing" in msg


def test_toml_syntax_error_is_one_line_with_line_number():
    err, msg = _error(BASE + "\n[contact]\nmu = 0.5 0.6\n")
    assert "t.toml, line 13" in msg and "TOML syntax" in msg


def test_dt_above_bound_is_rejected():
    err, msg = _error(_with("contact", "dt = 5e-4"))
    assert err.field == "contact.dt"
    assert "contact.dt = 0.0005: must be <=" in msg


def test_dt_bound_matches_engine():
    """The config's bound (lightest possible grain) is the engine's for that grain."""
    import numpy as np
    from hopperjam.state import GRAIN, State

    c = loads_config(BASE)
    st = State.from_arrays(np.array([0.0, 5.0]), np.array([0.0, 0.0]), np.array([0.85, 1.15]),
                           np.array([GRAIN, GRAIN]), density=c.density)
    assert dt_bound_for(c.contact, c.grains) == pytest.approx(dt_bound(c.contact_params(), st))


def test_config_layer_does_not_load_the_kernels():
    """Building and checking a config loads neither numba nor the engine (the config
    layer never reaches the kernels; it takes the parameters from hopperjam.params)."""
    import subprocess
    import sys

    code = ("import sys; from hopperjam.config import load_config; "
            f"c = load_config({str(ROOT / 'configs' / 'quick.toml')!r}); c.contact_params(); "
            "c.fill_grains(); print(sorted(m for m in sys.modules "
            "if m.split('.')[0] == 'numba' or m in ('hopperjam.engines.cpu', 'hopperjam.kernels')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"


def test_overdamped_rejected():
    err, msg = _error(_with("contact", "gamma_n = 1e5"))
    assert err.field == "contact.gamma_n" and "overdamped" in msg


def test_geometry_errors_are_config_errors():
    err, msg = _error(BASE.replace("w = 6", "w = 40"))
    assert err.field == "hopper.width" and "hopper.width = 30" in msg
    err, msg = _error(BASE.replace("height = 20", "height = 35"))
    assert err.field == "fill.height" and "must be <=" in msg


def test_missing_file():
    with pytest.raises(ConfigError, match="cannot read"):
        load_config("/nonexistent/x.toml")


@pytest.mark.parametrize("name", ["paper.toml", "quick.toml"])
def test_shipped_configs_load(name):
    c = load_config(ROOT / "configs" / name)
    h = c.geometry()
    assert h.n_orifices == 2
    assert c.contact_params().kn == 2e6 and c.contact.dt == 2.5e-5 and c.contact.mu == 0.5
    assert c.fill.height <= c.hopper.wall_height


def test_paper_config_is_the_paper():
    c = load_config(ROOT / "configs" / "paper.toml")
    h = c.hopper
    assert c.fill.ke_threshold == 1e-8 and c.grains.p == 0.15 and c.contact.gamma_n == 50
    assert h.wall_height == pytest.approx(1.2 * h.width)
    assert h.width > 2 * h.w


def test_config_is_frozen():
    c = loads_config(BASE)
    with pytest.raises(Exception):
        c.contact.mu = 0.3


def test_docs_are_generated_and_current():
    md = config_markdown()
    for sec in ("grains", "contact", "hopper", "fill", "engine", "output"):
        assert f"## `[{sec}]`" in md
    for key in Config.model_fields["contact"].annotation.model_fields:
        assert f"| `{key}` |" in md
    assert "[mg/d]" in md and "[tau]" in md
    committed = (ROOT / "docs" / "config.md").read_text()
    assert committed == md + "\n", "docs/config.md is stale: run `hopperjam config-docs --out docs/config.md`"


def test_cuda_engine_with_replicas_is_accepted():
    cfg = loads_config(_with("engine", "kind = 'cuda'\nreplicas = 64"), "t.toml")
    assert cfg.engine.kind == "cuda" and cfg.engine.replicas == 64
    assert loads_config(BASE, "t.toml").engine.replicas == 1


def test_overrides_are_validated():
    """Config.with_overrides and model_copy(update=...) give a validated config:
    hopper.D = -3 is a ConfigError naming the field (model_copy took it unchecked);
    a field given None is unset; the source text stays with the file's config only."""
    from tiny import tiny_hopper

    from hopperjam import load_config
    from hopperjam.errors import ConfigError, HopperjamError

    cfg = load_config(tiny_hopper())
    assert cfg.source_text == tiny_hopper()
    new = cfg.with_overrides(hopper={"D": 3.0, "n_orifices": 2, "w": 2.0},
                             run={"n_avalanches": 7})
    assert (new.hopper.D, new.hopper.n_orifices, new.run.n_avalanches) == (
        3.0, 2, 7)
    assert new.source_text is None and load_config(new.to_toml()) == new
    assert load_config(new.to_dict()) == new
    with pytest.raises(ConfigError, match=r"hopper\.D = -3: must be > 0") as e:
        cfg.with_overrides(hopper={"D": -3})
    assert isinstance(e.value, HopperjamError) and e.value.field == "hopper.D"
    with pytest.raises(ConfigError, match=r"hopper\.D = -3: must be > 0"):
        cfg.model_copy(update={"hopper": {"D": -3}})
    sec = cfg.hopper.model_copy()
    assert cfg.model_copy(update={"hopper": sec}) == cfg
    assert cfg.with_overrides(engine={"threads": None}).engine.threads is None
    with pytest.raises(ConfigError, match="nope"):
        cfg.with_overrides(nope={"x": 1})
