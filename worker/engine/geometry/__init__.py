"""The jelly's geometry: the shapes' names and sizes (sizes), the shapes and their coordinate
contract (shapes), the exported mesh (mesh) and the on-disk cache of geometric tables (cache).
Nothing is imported here."""
