"""Hydra config tree of mtlfw (config groups: data, model, balancer, optim, trainer, logger, task, experiment, hparams_search)."""
