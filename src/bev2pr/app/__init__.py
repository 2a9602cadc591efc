"""The app wing: the commands and their wiring, above every other room of the house.

``bev2pr`` (the console script, :mod:`bev2pr.app.cli`) and its LightningCLI (:mod:`bev2pr.app.lightning_cli`),
the packaged configs (:mod:`bev2pr.app.config_files`), ``bev2pr report`` (:mod:`bev2pr.app.report`), ``bev2pr
export`` (:mod:`bev2pr.app.export`) and ``bev2pr place`` / ``bev2pr query`` (:mod:`bev2pr.app.place`). Nothing
below imports from here.
"""
