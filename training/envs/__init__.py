"""Vectorised training envs (LL, HL, flat) and their Gymnasium faces."""
