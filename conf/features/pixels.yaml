# Downsampled grayscale pixels ("Gray" in Chen et al.), then PCA.
name: pixels
backbone:
  _target_: mspr_torch.features.pixels.PixelsBackbone
  image_size: [48, 64]      # (H, W) thumbnail, INTER_AREA
  patch_size: null          # raw intensities; 8 = SeqSLAM patch normalisation (helps across illumination)
pca:
  _target_: mspr_torch.features.pca.PCA
  n_components: null        # fixed count, or null to use variance_fraction
  variance_fraction: 0.9    # the papers keep ~90%
  whiten: false
batch_size: 256
