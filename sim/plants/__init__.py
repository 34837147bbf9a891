"""Plant models and closed loops: benchmark plants (:mod:`.specs`), flight-stack plants (:mod:`.flight`),
all of them by name (:mod:`.registry`), excitation signals (:mod:`.excitation`), batch and sample-by-sample
closed-loop simulation (:mod:`.closed_loop`, :mod:`.stepping`), the trust study's cases (:mod:`.validation`) and its
random unseen loops (:mod:`.unseen`)."""
