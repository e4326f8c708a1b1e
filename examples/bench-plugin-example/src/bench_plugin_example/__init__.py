"""An example BAT-Bench model plugin (see docs/plugins.md of BAT-Bench)."""
