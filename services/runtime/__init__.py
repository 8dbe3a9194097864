"""Code every process shares: errors, logging, files, the frames between roles, snapshots, API keys."""
