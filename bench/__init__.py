"""Speed benchmarks: `make bench` -> bench/results.json."""
