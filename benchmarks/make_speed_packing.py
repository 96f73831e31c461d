"""Make src/hopperjam/data/speed_packing.npz: the settled hopper on which
hopperjam.studies.measure_speed times the engine for a study's pre-run estimate.

The hopper is the quick preset's single-orifice one (configs/studies/quick.toml: 24 d
wide, walls 22 d, one orifice of D = 3 d, filled to 18 d by sedimentation, seed 0,
settled to 1e-6 mgd per grain; 448 grains), so the speed is that of a dense packing with
its contacts, as in a discharge, not of grains falling apart (the lattice a fill starts
from, which gave 1.6 times the discharge's speed). Kept: per particle x, z [d],
diameter [d], kind, mass [m] and inertia [m d^2], and the box; velocities and contact
history are not (the packing is at rest).

    python benchmarks/make_speed_packing.py [FILL.ckpt.npz]

With a fill checkpoint of that hopper (e.g. runs/quick/fills/D3_n1_w0_s0_*/fill.ckpt.npz
of hopperjam reproduce --preset quick) it is read; else the fill is made (about a
minute of one core).
"""
import sys
import tempfile
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[1] / "src" / "hopperjam" / "data" / "speed_packing.npz"
PRESET = Path(__file__).resolve().parents[1] / "configs" / "studies" / "quick.toml"


def point_config() -> str:
    """The TOML of the quick preset's single-orifice D = 3 d point, from the preset itself
    (so the packing follows it), fill on one thread."""
    from hopperjam.studies import Study, dumps_toml

    (p,) = [q for q in Study.from_file(PRESET, Path(tempfile.mkdtemp()) / "q").points
            if q.n_orifices == 1 and q.D == 3.0]
    cfg = dict(p.config, engine=dict(p.config.get("engine", {}), threads=1))
    return dumps_toml(cfg)


def main():
    from hopperjam.checkpoint import load_checkpoint

    if len(sys.argv) > 1:
        ckpt = Path(sys.argv[1])
    else:
        from hopperjam import cli

        tmp = Path(tempfile.mkdtemp())
        (tmp / "speed.toml").write_text(point_config())
        assert cli.main(["fill", str(tmp / "speed.toml"), "--out", str(tmp / "fill")]) == 0
        ckpt = tmp / "fill" / "fill.ckpt.npz"
    eng, _, _ = load_checkpoint(ckpt, threads=1)
    st = eng.state
    np.savez_compressed(OUT, x=st.x, z=st.z, diameter=st.diameter, kind=st.kind, mass=st.mass,
                        inertia=st.inertia, box=np.asarray(st.box, float))
    print(f"wrote {OUT}: {st.n_grains} grains, {st.x.size} particles, "
          f"{OUT.stat().st_size} bytes")


if __name__ == "__main__":
    main()
