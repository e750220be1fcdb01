"""BEV pictures and plots."""
