"""Research scripts: how the shipped artifacts were made. Run from the repository's root
(``python -m research.quadruped.train_policy --help``); not part of the installed packages."""
