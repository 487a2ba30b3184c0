"""Stage entry points: one module per stages/NAME.toml, each a thin wrapper over library code."""
