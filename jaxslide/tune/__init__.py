"""What we optimise: gain tuning and sensitivity studies over batches of collision scenarios."""
