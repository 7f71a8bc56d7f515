# Corridor (Milford 2013), VPR-Bench layout: ref/, query/, ground_truth_new.npy.
_target_: mspr_torch.data.loaders.load_corridor
data_dir: ${paths.data_dir}/corridor
ground_truth_file: ground_truth_new.npy
tolerance_frames: 2
