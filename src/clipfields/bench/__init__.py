"""Benchmarks: each part is a module with ``run(quick) -> dict``; ``runner`` runs them all."""
