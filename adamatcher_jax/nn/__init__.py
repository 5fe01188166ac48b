"""Parameter-owning NNX modules (backbone, attention, interaction, fine head, model)."""
