"""Figures drawn from results: each module takes data (a results frame, a record, recorded runs)
and writes a PNG atomically; none computes results (matplotlib, Agg backend)."""
