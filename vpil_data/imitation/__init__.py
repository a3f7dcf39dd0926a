"""Learning a policy from Γ± (or demonstrations): adversarial imitation and behaviour cloning."""
