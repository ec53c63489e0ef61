"""Built-in classifier and predictor plugins, registered through entry points in
pyproject.toml exactly as a third-party package registers its own."""
