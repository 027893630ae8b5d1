"""Post-processing from records alone: analysis measures, the paper's figures, the validation against the paper."""
