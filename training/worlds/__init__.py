"""Worlds prepared for training: grid backends, slots and the stream of fresh homes."""
