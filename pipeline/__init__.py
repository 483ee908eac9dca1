"""safeset's offline library: pure functions on arrays and tensors that the stages under ``stages/`` call."""
