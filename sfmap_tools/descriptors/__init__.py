"""Global descriptors of map frames and queries (built-in, training-free models)."""
