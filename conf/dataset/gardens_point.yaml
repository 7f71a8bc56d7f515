# GardensPoint Walking (QUT): day_left, day_right, night_right; 200 frame-aligned frames each.
_target_: mspr_torch.data.loaders.load_gardens_point
data_dir: ${paths.data_dir}/gardens_point_walking/GardensPointWalking
reference: day_left
query: day_right
tolerance_frames: 2
train_traverses: []  # more traverses of the reference's route to train the heads on (never the query)
