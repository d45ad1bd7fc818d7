"""Agents: act(), update() -> metrics, state_dict()."""
