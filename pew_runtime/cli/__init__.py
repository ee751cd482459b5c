"""The ``pew-nav`` command line: the dispatcher and what every subcommand shares."""
