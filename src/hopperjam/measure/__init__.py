"""Measurements on running simulations: per-grain stress, flow sampling, profiles."""
