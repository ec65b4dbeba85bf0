"""What a user runs over many rollouts: the closed-loop suite, counterfactual sweeps and their reports,
plots and recordings, the demo (composing sim, metrics and viz)."""
