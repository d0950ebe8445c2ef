"""moomins.datamodules."""
