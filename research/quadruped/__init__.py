"""The quadruped's training scripts: the low-level policy (``train_policy``), its distillation
(``distill``) and the autoencoder of its condensed state (``train_latent``). They write the files
``envs/quadruped/data/`` ships; the env only reads them."""
