"""Recordings (the stable capture input format), their synthesis from motions, model features."""
