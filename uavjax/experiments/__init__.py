"""Experiments: sweep files, the chunked runner, results tables, plots, recordings, benches."""
