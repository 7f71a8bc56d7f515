# Eynsham (Cummins & Newman 2011): first loop = reference, second loop = query.
# Get it from Zenodo record 1243106 (https://zenodo.org/record/1243106, Eynsham.zip) and unzip
# it so that data_dir holds Images/grab_<sec>.<frac>-<tile>.ppm and Route_map/Eynsham.kml.
_target_: mspr_torch.data.eynsham.load_eynsham
data_dir: ${paths.data_dir}/eynsham
layout: auto              # zenodo (Images/ + Route_map/Eynsham.kml) | utm_folders | auto
tiles: [0, 1, 2, 3, 4]    # Ladybug tiles stitched into each frame
skip_leading_panoramas: 1 # the archive's first panorama precedes the GPS track
# the papers (Cummins & Newman; Chen et al.) use 40 m; 25 is the VPR benchmark convention
tolerance_m: 40.0         # the papers (Chen et al.); 25 for the VPR benchmark convention
