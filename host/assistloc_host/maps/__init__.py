"""Map files shared by SLAM (which writes them) and navigation (which plans on them)."""
