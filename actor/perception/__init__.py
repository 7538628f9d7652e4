"""Perception on the robot: person detection and tracking for the following task."""
