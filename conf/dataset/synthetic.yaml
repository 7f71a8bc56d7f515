# The built-in demo route: a procedural street (day reference, dusk query at a varying
# speed), generated from the seed, no files. Frames are 1 m apart on the reference;
# ground truth is every reference frame within tolerance_m of the query position.
_target_: mspr_torch.data.synthetic.load_synthetic
n_frames: 600                 # reference frames (route length = (n_frames - 1) * frame_spacing_m)
seed: 0
image_size: [96, 128]         # H, W
frame_spacing_m: 1.0
query_speed_range: [0.7, 1.3] # query speed relative to the reference, varies smoothly
query_lateral_m: 1.0          # largest lateral offset of the query camera (lane change)
aliasing: 0.5                 # fraction of the route made of repeated look-alike motifs
appearance_change: 1.0        # day -> dusk strength, 0..1
tolerance_m: 3.0              # ground-truth radius: +-3 reference frames
odometry_scale_error: 0.03    # the query's odometer reads 3 % long (drift); resampling uses odometry, ground truth positions
name: synthetic
train_conditions: []          # dusk strengths of more reference-path traverses to train the heads on, e.g. [0.5]
cache_dir: ${oc.select:paths.cache_dir,null}  # rendered routes kept beside the feature cache (null: render every run)
