"""Repositories: queries only, no commits (the service layer commits)."""
