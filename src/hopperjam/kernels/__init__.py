"""numba-compiled hot loops. Functions here take arrays and scalars only; this
package imports nothing from config, I/O or plotting."""
from .contact import contact_time, hooke_history, hooke_history_3d, restitution  # noqa: F401
