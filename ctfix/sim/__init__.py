"""Simulation of the fixture runtime on the Mark I: scenarios, metrics, plots."""
