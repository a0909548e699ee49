"""s2t_gym: trajectory prediction as a Gymnasium benchmark."""
