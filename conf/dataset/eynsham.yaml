# Eynsham (Cummins & Newman 2011): first loop = reference, second loop = query; 40 m tolerance.
_target_: mspr_torch.data.eynsham.load_eynsham
data_dir: ${paths.data_dir}/eynsham
layout: auto              # zenodo (Images/ + Route_map/Eynsham.kml) | utm_folders | auto
tiles: [0, 1, 2, 3, 4]    # Ladybug tiles stitched into each frame
tolerance_m: 40.0
