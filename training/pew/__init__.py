"""PEW: labels, the data set, supervised training and held-out accuracy."""
