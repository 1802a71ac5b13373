"""Synthetic metric-hand dataset generator (FreiHAND layout); see docs/SYNTH.md."""
