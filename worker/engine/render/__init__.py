"""The renderers: the fast differentiable ones (fastrender, facetrender), Mitsuba's light
tracing (mitsuba_render) and the backend they share (backend: libLLVM and the variant), the
printed top as they see it (printed) and the picture of the dessert (dessert). Nothing is
imported here: Mitsuba and Dr.Jit load only when a renderer is used."""
