"""Command-line tools of nric (installed as the import package ``nric_cli``).

``nric``       :mod:`nric_cli.main`: subcommands ``info``, ``encode``, ``decode``, ``view`` (and the
               commands other ``commands_*`` modules register, such as ``interpolate``).
``nric-view``  :mod:`nric_cli.view`: the polyscope viewer (needs the ``viz`` extra).

Importing this package is cheap: numpy, torch, trimesh and polyscope are imported inside the command
handlers, so ``nric --help`` answers at once.
"""
