"""The reward models, used in both processes: the per-type masked MLPs, the joint reward, the
losses, the labels each feedback type becomes, the trainer and the validation gates."""
