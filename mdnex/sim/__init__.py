"""Log-replay closed-loop simulation (rollout model, observations)."""
