"""The trial runner: a headless state machine that drives a backend through the controller, watches safety,
records every attempt, and commits outcomes. Faces (CLI, TUI) subscribe to its events and never drive it directly.
"""
