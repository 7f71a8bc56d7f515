# Place categorisation set, torchvision ImageFolder layout: data_dir/<class>/<image>.
# For categorise.py only (python categorise.py dataset.data_dir=/path/to/classes);
# train.py and eval.py refuse it (caller), since they match route pairs.
_target_: mspr_torch.categorise.data.load_categories
data_dir: null             # one sub-folder of images per class (required)
train_per_class: 100       # training images per class, the scene-set protocol; the rest test
seed: ${seed}              # seed of the per-class draw
name: categories
caller: ${task_name}       # categorise.py sets task_name=categorise
