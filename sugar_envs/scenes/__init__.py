"""Generated pre-training scenes: object catalogue, scene generator, grasps, referring expressions, shards."""
