"""Fields: ``lerf_field`` (the hash-grid language branch of vqff-lerf). Submodules are imported directly."""
