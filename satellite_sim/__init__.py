"""Emulator of the OOS-Sim micro-macro facility: plant dynamics, satellite / arm / contact nodes, recorder, runner."""
