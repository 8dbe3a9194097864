"""Map quality: scores against a ground truth, and reading truth files."""
