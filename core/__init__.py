"""tiltscan core: the pipeline itself (pure computation, no threads, sockets or UI)."""
