"""Evaluation: the feed of simulated ticks, scoring, peers, benchmark, Monte Carlo, demo and
the main job."""
