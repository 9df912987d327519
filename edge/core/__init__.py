"""The pure numeric core: SKEL/1 frames, topologies, bone fitting, estimation, the Kalman bank,
the sensor pipeline and offline cleaning. Arrays in, arrays out: no network, no threads, no
process plumbing (the import-linter contracts in pyproject.toml keep it so)."""
