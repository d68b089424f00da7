"""What Blender's UI draws: the scene settings (``properties``) and the panel, its subpanels and menus (``panels``)."""
