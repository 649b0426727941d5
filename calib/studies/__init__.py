"""Studies and benchmarks that measure the toolkit: the few-shot study, the solver benchmark."""
