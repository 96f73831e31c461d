"""The contact-law and integration parameters, and the time-step rule, in plain Python.

Nothing here imports numba: the config layer (:mod:`hopperjam.config`) builds and checks
these without loading the engine or its kernels. :mod:`hopperjam.engines.cpu` re-exports
them. Units: d, m, tau = sqrt(d/g) (so g = 1).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class ContactParams:
    """Contact-law and integration parameters (defaults: the paper / Rycroft et al. 2009).

    kn [mg/d], kt [mg/d] (None: 2/7 kn), gamma_n [1/tau], gamma_t [1/tau]
    (None: gamma_n / 2), mu [-], dt [tau], skin [d] (Verlet-list skin), g [d/tau^2],
    overlap_max [d] (largest overlap tolerated before the run stops).
    """

    kn: float = 2.0e6
    kt: float | None = None
    gamma_n: float = 50.0
    gamma_t: float | None = None
    mu: float = 0.5
    dt: float = 2.5e-5
    skin: float = 0.1
    g: float = 1.0
    overlap_max: float = 0.05

    @property
    def kt_(self):
        return 2.0 / 7.0 * self.kn if self.kt is None else self.kt

    @property
    def gamma_t_(self):
        return 0.5 * self.gamma_n if self.gamma_t is None else self.gamma_t

    def as_dict(self):
        return asdict(self)


#: the dt stability bound is this fraction of the shortest binary contact time
DT_FRACTION_OF_CONTACT_TIME = 0.1


def dt_limit(kn: float, gamma_n: float, meff: float) -> float:
    """The stability bound on dt [tau] for a contact of effective mass ``meff`` [m]:
    :data:`DT_FRACTION_OF_CONTACT_TIME` of the binary contact time of the damped
    linear spring, t_c = pi / sqrt(kn/m_eff - gamma_n^2/4) (kn [mg/d], gamma_n
    [1/tau]); 0 when the contact is overdamped (no t_c)."""
    w2 = kn / meff - 0.25 * gamma_n * gamma_n
    if w2 <= 0.0:
        return 0.0
    return DT_FRACTION_OF_CONTACT_TIME * math.pi / math.sqrt(w2)
