"""Planners over a learned world model."""
