"""The tiny hopper that the run, render, study and LAMMPS-engine tests share.

About 120 grains (diameter 1 d, the default polydispersity) in a hopper 12 d wide with one
orifice of D = 2.5 d, filled to 9.6 d. The contacts are soft and fast (kn = 2e5 mg/d,
dt = 5e-5 tau), so a fill and a few avalanches take seconds.
"""


def tiny_hopper(ke_threshold: float = 1e-5, threads: int | None = 1) -> str:
    """TOML text of the [contact], [hopper], [fill] and (``threads`` given) [engine]
    sections. ``ke_threshold`` [mgd per grain] is how settled the fill must be. The text
    has no braces, so a test can append a template and call ``str.format`` on the
    whole."""
    text = f"""\
[contact]
kn = 2e5
dt = 5e-5

[hopper]
width = 12.0
wall_height = 14.4
D = 2.5

[fill]
height = 9.6
seed = 1
ke_threshold = {ke_threshold:g}
t_max = 40.0
"""
    if threads is not None:
        text += f"\n[engine]\nthreads = {threads}\n"
    return text + "\n"
