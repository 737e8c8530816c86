"""Scenario presets (TOML), installed as the package ``cilqr_agent.presets``."""
