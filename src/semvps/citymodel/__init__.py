"""City models: the Scene type, readers and the synthetic city generator."""
