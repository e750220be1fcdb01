"""Challenging-scene filter stage."""
