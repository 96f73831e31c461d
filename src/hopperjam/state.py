"""The one state container: plain, contiguous numpy arrays.

Units throughout: lengths in d (mean grain diameter), masses in m (mean grain
mass, or whatever the mass convention gives), time in tau = sqrt(d/g).

Coordinates: the simulation plane is (x, z) with z vertical (the paper's axes).
Arrays hold them as ``x`` (horizontal) and ``z`` (vertical). The angular
velocity ``omega`` is about the out-of-plane axis such that (x, z, out) is
right-handed in the same way LAMMPS' (x, y, z) is: a LAMMPS 2D state maps as
x -> x, y -> z, omega_z -> omega, with no sign change.

Particle kinds: ``GRAIN`` (mobile), ``WALL`` (frozen wall particle),
``PLUG`` (frozen, removable orifice plug). Frozen particles have
``inv_mass == inv_inertia == 0``, which makes the kernels treat them exactly as
LAMMPS treats particles held by ``fix freeze``: they never move, and the
effective mass of a grain-frozen contact is the grain's mass.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GRAIN = 0
WALL = 1
PLUG = 2
KIND_NAMES = ("grain", "wall", "plug")

#: per-particle arrays, with dtypes; all of shape (N,)
PER_PARTICLE = {
    "x": np.float64,
    "z": np.float64,
    "vx": np.float64,
    "vz": np.float64,
    "omega": np.float64,
    "fx": np.float64,
    "fz": np.float64,
    "torque": np.float64,
    "radius": np.float64,
    "mass": np.float64,
    "inertia": np.float64,
    "inv_mass": np.float64,
    "inv_inertia": np.float64,
    "kind": np.int8,
    "pid": np.int64,
}

MASS_CONVENTIONS = ("disc", "lammps-sphere")


def mass_and_inertia(diameter, density, convention):
    """Mass and moment of inertia of discs of the given diameters.

    ``disc``: mass = density * pi d^2 / 4 (density per unit area), I = m r^2 / 2.
    ``lammps-sphere``: mass = density * pi d^3 / 6, I = 2/5 m r^2 -- what LAMMPS
    ``atom_style sphere`` gives a particle in a 2D run.
    """
    d = np.asarray(diameter, dtype=np.float64)
    r = 0.5 * d
    if convention == "disc":
        m = density * np.pi * d * d / 4.0
        inertia = 0.5 * m * r * r
    elif convention == "lammps-sphere":
        m = density * np.pi * d ** 3 / 6.0
        inertia = 0.4 * m * r * r
    else:
        raise ValueError(f"mass convention {convention!r}: must be one of {MASS_CONVENTIONS}")
    return m, inertia


def unit_mean_mass_density(p, convention):
    """Density that gives diameters uniform in [(1-p), (1+p)] d a mean mass of 1 m."""
    if convention == "disc":
        mean_d2 = 1.0 + p * p / 3.0  # <d^2> of U(1-p, 1+p)
        return 4.0 / (np.pi * mean_d2)
    mean_d3 = 1.0 + p * p  # <d^3> of U(1-p, 1+p)
    return 6.0 / (np.pi * mean_d3)


@dataclass
class Contacts:
    """Half (i < j never required; each unordered pair once) Verlet list with history.

    ``pi, pj``: int32 (P,) pair indices, grouped by ``pi`` (CSR rows in ``row``);
    ``sx, sz``: float64 (P,) stored tangential (shear) displacement of the pair,
    in the global frame, as LAMMPS keeps it for particle ``pi`` (the force on
    ``pi`` is ``-kt * s``); ``x0, z0``: positions at the last build.
    ``capacity`` is the fixed buffer size; ``npairs`` the used part.
    """

    pi: np.ndarray
    pj: np.ndarray
    sx: np.ndarray
    sz: np.ndarray
    npairs: int
    x0: np.ndarray
    z0: np.ndarray
    builds: int = 0

    @classmethod
    def empty(cls, n, capacity):
        return cls(
            pi=np.zeros(capacity, np.int32),
            pj=np.zeros(capacity, np.int32),
            sx=np.zeros(capacity, np.float64),
            sz=np.zeros(capacity, np.float64),
            npairs=0,
            x0=np.zeros(n, np.float64),
            z0=np.zeros(n, np.float64),
        )

    @property
    def capacity(self):
        return self.pi.shape[0]

    def touching_count(self):
        s = slice(0, self.npairs)
        return int(np.count_nonzero((self.sx[s] != 0.0) | (self.sz[s] != 0.0)))


@dataclass
class State:
    """Particles of a 2D granular system. Every array has shape (N,).

    Fields: positions ``x, z`` [d]; velocities ``vx, vz`` [d/tau]; angular
    velocity ``omega`` [1/tau]; forces ``fx, fz`` [m g] and ``torque`` [m g d]
    from the last force evaluation; ``radius`` [d]; ``mass`` [m];
    ``inertia`` [m d^2]; ``inv_mass, inv_inertia`` (0 for frozen particles);
    ``kind`` (GRAIN, WALL, PLUG); ``pid``, a persistent particle id (the order of
    the arrays changes when the engine sorts particles by cell).
    """

    x: np.ndarray
    z: np.ndarray
    vx: np.ndarray
    vz: np.ndarray
    omega: np.ndarray
    fx: np.ndarray
    fz: np.ndarray
    torque: np.ndarray
    radius: np.ndarray
    mass: np.ndarray
    inertia: np.ndarray
    inv_mass: np.ndarray
    inv_inertia: np.ndarray
    kind: np.ndarray
    pid: np.ndarray
    box: tuple = (0.0, 1.0, 0.0, 1.0)  # xlo, xhi, zlo, zhi [d]
    step: int = 0
    time: float = 0.0
    meta: dict = field(default_factory=dict)

    # ----------------------------------------------------------------- build
    @classmethod
    def from_arrays(cls, x, z, diameter, kind, mass=None, inertia=None, *, density=None,
                    convention="disc", vx=None, vz=None, omega=None, pid=None, box=None):
        """Build a state, validating shapes and dtypes once, here at the boundary.

        Either give ``mass`` and ``inertia`` per particle, or a ``density`` and a
        mass ``convention`` (see :func:`mass_and_inertia`).
        """
        x = np.ascontiguousarray(x, dtype=np.float64)
        n = x.shape[0]
        if x.ndim != 1:
            raise ValueError(f"x: expected shape (N,), got {x.shape}")

        def arr(a, name, dtype=np.float64, default=0.0):
            if a is None:
                return np.full(n, default, dtype)
            a = np.ascontiguousarray(a, dtype=dtype)
            if a.shape != (n,):
                raise ValueError(f"{name}: expected shape ({n},), got {a.shape}")
            return a.copy()

        z = arr(z, "z")
        diameter = arr(diameter, "diameter")
        if np.any(~np.isfinite(diameter)) or np.any(diameter <= 0):
            raise ValueError("diameter: every diameter must be finite and > 0")
        kind = arr(kind, "kind", np.int8)
        if np.any((kind < GRAIN) | (kind > PLUG)):
            raise ValueError("kind: values must be 0 (grain), 1 (wall) or 2 (plug)")
        if mass is None:
            if density is None:
                raise ValueError("give either mass and inertia, or density")
            mass, inertia = mass_and_inertia(diameter, density, convention)
        mass = arr(mass, "mass")
        inertia = arr(inertia, "inertia")
        mobile = kind == GRAIN
        inv_mass = np.where(mobile, 1.0 / mass, 0.0)
        inv_inertia = np.where(mobile, 1.0 / inertia, 0.0)
        if pid is None:
            pid = np.arange(n, dtype=np.int64)
        if box is None:
            pad = 2.0 * float(diameter.max()) if n else 1.0
            box = (float(x.min()) - pad, float(x.max()) + pad, float(z.min()) - pad, float(z.max()) + pad)
        st = cls(x=x.copy(), z=z, vx=arr(vx, "vx"), vz=arr(vz, "vz"), omega=arr(omega, "omega"),
                 fx=np.zeros(n), fz=np.zeros(n), torque=np.zeros(n), radius=0.5 * diameter,
                 mass=mass, inertia=inertia, inv_mass=inv_mass, inv_inertia=inv_inertia,
                 kind=kind, pid=arr(pid, "pid", np.int64), box=tuple(float(b) for b in box))
        st.vx[~mobile] = 0.0
        st.vz[~mobile] = 0.0
        st.omega[~mobile] = 0.0
        return st

    # --------------------------------------------------------------- queries
    @property
    def n(self):
        return self.x.shape[0]

    @property
    def diameter(self):
        return 2.0 * self.radius

    @property
    def mobile(self):
        return self.kind == GRAIN

    @property
    def n_grains(self):
        return int(np.count_nonzero(self.kind == GRAIN))

    def kinetic_energy(self):
        """Total translational + rotational kinetic energy of the grains [m g d]."""
        g = self.mobile
        return float(0.5 * np.sum(self.mass[g] * (self.vx[g] ** 2 + self.vz[g] ** 2))
                     + 0.5 * np.sum(self.inertia[g] * self.omega[g] ** 2))

    def index_of(self, pids):
        """Current array indices of the particles with the given persistent ids."""
        order = np.argsort(self.pid)
        pos = np.searchsorted(self.pid[order], pids)
        return order[pos]

    # ------------------------------------------------------------ mutations
    def arrays(self):
        return {k: getattr(self, k) for k in PER_PARTICLE}

    def permute(self, perm):
        """Reorder every per-particle array: new[k] = old[perm[k]]."""
        for k in PER_PARTICLE:
            setattr(self, k, np.ascontiguousarray(getattr(self, k)[perm]))

    def remove(self, mask):
        """Delete the particles where ``mask`` is true (e.g. the plugs, to open)."""
        keep = ~np.asarray(mask, dtype=bool)
        for k in PER_PARTICLE:
            setattr(self, k, np.ascontiguousarray(getattr(self, k)[keep]))
        return keep

    def copy(self):
        st = State(**{k: getattr(self, k).copy() for k in PER_PARTICLE}, box=self.box,
                   step=self.step, time=self.time, meta=dict(self.meta))
        return st
