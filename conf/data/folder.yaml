# The user's own photo: image.(png|jpg) + camera.(json|yaml) [+ masks/ [+ amodal/]]; the keys
# and their defaults are in moomins/datamodules/readers/folder.py::FolderOptions (data.dir is required).
defaults:
  - base_folder
  - _self_
