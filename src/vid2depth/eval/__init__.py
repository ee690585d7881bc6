"""Evaluation, inference and export.

- `metrics`: the seven depth metrics, Garg crop, median scaling, averaging (one place for all).
- `depth`: evaluation over a set of images (resizing, caps, the paper's table, JSON).
- `kitti_depth`: KITTI Eigen-split ground truth from velodyne scans; test lists.
- `kitti_odometry`: KITTI odometry sequences for the ego-motion evaluation.
- `pose`: snippet ATE (SfMLearner's number and the true RMSE), trajectory chaining, KITTI/TUM files.
- `evaluate`: the evaluations that run the networks (KITTI and the synthetic world).
- `infer`: depth and ego-motion for images, folders and videos; `infer_to_files` writes every output.
- `export`: both networks to ONNX.
- `visualize`: colour-mapped depth, trajectory plots, PLY point clouds, MP4.
"""
