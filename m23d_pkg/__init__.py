"""m23d: training, export and CLI around the m23d_infer runtime."""
