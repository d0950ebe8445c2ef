"""moomins.models."""
