"""Real device drivers, one module per bus (imported lazily by the backend registry)."""
