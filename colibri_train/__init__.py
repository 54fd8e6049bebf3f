"""ColibriDoc training: TEP detector and trocar-axis regressor."""
