"""safeset runtime: load a safe-set artifact and filter a policy's actions (numpy + zarr only)."""
