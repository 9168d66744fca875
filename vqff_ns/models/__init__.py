"""Feature-field models: ``lerf`` (vqff-lerf, nerfacto + LERF language field). Submodules are imported directly."""
