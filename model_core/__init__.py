"""Model core: geometry, synthetic data, networks, training, evaluation and inference pipelines."""
