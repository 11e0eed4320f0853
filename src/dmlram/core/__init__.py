"""The plumbing every stage shares: errors, params (validated in one place), the CLI and
timing of a stage, atomic writes, Arrow helpers, file layout and model ids, figures, Ray."""
