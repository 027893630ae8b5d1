"""The simulated box: the scene (TOML -> dataclasses), the body table and its hull cache, the six walls and the NSCD model."""
