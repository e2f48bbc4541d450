"""daslam."""
