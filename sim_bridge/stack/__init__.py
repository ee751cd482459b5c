"""The deployed stack as processes: the launcher and ``pew-nav demo``."""
