"""moomins.synth."""
