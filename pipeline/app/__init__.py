"""The top layer: the ``bridgeid`` command line and the runs it composes (demo, live, soak,
simulated acquisition, router)."""
