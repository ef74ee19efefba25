# torchvision ResNet-18 + FPN, panoptic-FPN merge to 32 channels at stride 4.
# ImageNet initialisation only from a local file: backbone.weights=/path/to/resnet18.pth
name: resnet18_fpn
out_channels: 32
weights: null
