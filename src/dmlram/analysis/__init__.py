"""What the headline does, beyond its scores: explanations and closed-loop rollouts."""
