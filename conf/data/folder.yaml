# The user's own photo: image.(png|jpg) + camera.(json|yaml) [+ masks/ [+ amodal/]].
reader: folder
dir: ???
image: null
downscale: 1
