"""The paper's experiments as reproducible runs (SPEC §9)."""
