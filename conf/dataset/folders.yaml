# Any two image folders. Ground truth: ground_truth_file, else positions CSVs + tolerance_m,
# else frame alignment with tolerance_frames.
_target_: mspr_torch.data.loaders.load_folders
reference_dir: ???
query_dir: ???
pairing: index            # index | name
tolerance_frames: 2
reference_positions: null # CSV with header x,y (metres) or lat,lon (degrees)
query_positions: null
tolerance_m: null
ground_truth_file: null
reference_odometry: null  # CSV with header distance_m, one row per frame: resampling uses it, not the positions
query_odometry: null
train_traverses: []        # image folders of more traverses of the reference's route, aligned with it, to train the heads on
