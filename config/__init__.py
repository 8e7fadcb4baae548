"""Configuration files shipped with rigd (sim.toml is the embedded default)."""
