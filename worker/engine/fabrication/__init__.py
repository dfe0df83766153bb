"""From the design to the kitchen: the printer profiles (printers), the mold (mold), the print
files of the route (route), the walls' thickness and the printable top (walls), and the
recipe (recipe). Nothing is imported here."""
