# torchvision ResNet-18 cut after layer3 (256 channels), globally averaged, then PCA.
# Offline: download the weights file elsewhere and set weights_path (weights is then ignored).
name: convnet
backbone:
  _target_: mspr_torch.features.convnet.ConvNetBackbone
  arch: resnet18            # resnet18 | resnet50 | vgg16
  layer: layer3             # layer1..layer4 for ResNets, a features index (int) for VGG
  pool: avg                 # avg | max
  input_size: [240, 320]    # (H, W); keeps the 3:4 aspect of most route cameras
  weights: IMAGENET1K_V1    # torchvision weights name, or null for random init
  weights_path: null        # local state_dict file (e.g. resnet18-f37072fd.pth)
pca:
  _target_: mspr_torch.features.pca.PCA
  n_components: null
  variance_fraction: 0.9
  whiten: false
batch_size: 32
