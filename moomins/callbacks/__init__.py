"""moomins.callbacks."""
