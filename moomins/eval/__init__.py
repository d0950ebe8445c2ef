"""moomins.eval."""
