"""Raw Lyft / nuScenes logs to geographically disjoint KITTI-format sets with traversal indexes."""
