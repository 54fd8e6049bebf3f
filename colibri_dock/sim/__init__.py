"""Closed-loop docking simulation: world (eye + trocar), robot, safety layer, perception,
planner; randomized trials, metrics and reports (``colibri-dock sim``)."""
