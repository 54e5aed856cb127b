"""Launcher internals: the workspace set-up (stdlib only) and the graph supervisor."""
