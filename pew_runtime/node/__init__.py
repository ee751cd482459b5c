"""The onboard node: the runtime, its loops, config, sensor adaptation, TF, ``run`` and
``replay``."""
