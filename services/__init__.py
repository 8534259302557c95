"""The shop-floor services around the engine: API, workers, robot gateway, shared code."""
