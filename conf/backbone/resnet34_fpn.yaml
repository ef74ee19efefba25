# torchvision ResNet-34 + FPN, panoptic-FPN merge to 32 channels at stride 4.
# ImageNet initialisation only from a local file: backbone.weights=/path/to/resnet34.pth
name: resnet34_fpn
out_channels: 32
weights: null
