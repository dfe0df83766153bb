"""The design pipeline's pieces around the optimiser: the plan of a request (plan, auto,
plate), the start and the optimisation (ot, optimize), and what a design costs and how long
it takes (cost, eta). Nothing is imported here."""
