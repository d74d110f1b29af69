"""Networks of AutoAvatar: pose compressors, UV UNet, signed-height encoding and SDF decoder."""
