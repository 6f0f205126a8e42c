"""Prompts and the open/closed-loop planning loop."""
