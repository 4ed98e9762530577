"""The shipped signal maps (TOML): identity (our DBC) and toyota_rav4."""
