"""How good the picture is: the figures' convention (metrics), the alignment before scoring
(align) and the verification renders and tolerance report (verify). Nothing is imported
here."""
