"""Command-line tools of nric (installed as the import package ``nric_cli``).

``nric``       :mod:`nric_cli.main`: subcommands ``info``, ``encode``, ``decode``, ``view``, ``plot`` (and the
               commands other ``commands_*`` modules register, such as ``interpolate``).
``nric-view``  :mod:`nric_cli.view`: the polyscope viewer (needs the ``viz`` extra); its scene is
               :mod:`nric_cli.viewer`, what it paints :mod:`nric_cli.quantities`, its pictures
               :mod:`nric_cli.render`.
``nric plot``  :mod:`nric_cli.plot`: figures of interpolation reports (needs the ``plot`` extra, matplotlib);
               reports are read by :mod:`nric_cli.reports`.

Importing this package is cheap: numpy, torch, trimesh, polyscope and matplotlib are imported inside the command
handlers, so ``nric --help`` answers at once.
"""
