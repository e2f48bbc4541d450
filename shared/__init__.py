"""daslam.shared: what every process agrees on — key expressions, messages, config, the Zenoh session and node runtime."""
