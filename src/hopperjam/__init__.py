"""hopperjam: jamming and unjamming of 2D granular flow through multi-orifice hoppers.

Units: lengths in d (mean grain diameter), masses in m (mean grain mass),
time in tau = sqrt(d/g).
"""
__version__ = "0.1.0"
