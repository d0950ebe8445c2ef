# Use the masks the scene reader loaded (ground truth for BOP and synthetic scenes).
name: gt
