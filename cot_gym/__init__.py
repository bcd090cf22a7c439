"""cot-gym: the Gymnasium side (environments, experts, demo collection, wrappers, evaluation)."""
