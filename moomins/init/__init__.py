"""moomins.init."""
