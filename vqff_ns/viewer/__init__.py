"""Viewer helpers: ``relevancy`` (text prompt -> LERF relevancy outputs). Submodules are imported directly."""
