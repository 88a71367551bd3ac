"""The Rate(th) panels: exact curves (no plotting grid between frames), th10 and each curve's Rate(th10) in
the legend, and one colour per method whatever the order the methods are given in."""
import numpy as np

from model.plotting import headless_pyplot
from tools.eval_methods import METHODS, method_colors
from tools.rate_metrics import SHOWN_FROM_PX, draw_rates, rate, rate_steps


def test_the_drawn_curve_is_the_exact_rate_between_frames():
    chamfers = np.array([11.0, 3.0, 250.0, 11.0, 0.2])
    x, y = rate_steps(chamfers)
    # where="post": the value drawn over [x[i], x[i+1]) is y[i]; a frame below SHOWN_FROM_PX is drawn at it
    for th in (1.5, 2.9, 3.1, 10.99, 11.01, 249.0, 251.0):
        drawn = y[np.searchsorted(x, th, side="right") - 1]
        assert drawn == rate(chamfers, np.array([th]))[0]
    assert y[-1] == 1.0 and x[0] == SHOWN_FROM_PX and y[0] == 0.0


def _panel(curves):
    plt = headless_pyplot()
    figure, axis = plt.subplots()
    reference = np.linspace(20.0, 2000.0, 100)
    draw_rates(axis, curves, reference, 40.0, "t", colors=method_colors())
    legend = [text.get_text() for text in axis.get_legend().get_texts()]
    colours = {line.get_label(): line.get_color() for line in axis.get_lines()}
    plt.close(figure)
    return legend, colours


def test_th10_and_each_curves_rate_at_it_are_in_the_legend_and_a_method_keeps_its_colour():
    mixed, random = np.full(10, 5.0), np.linspace(10.0, 100.0, 10)
    legend, colours = _panel({"Mixed": mixed, "Random": random})
    assert "Mixed 1.00" in legend and "Random 0.30" in legend and "th10 = 40 px" in legend
    assert "No Optimization 0.01" in legend
    _, reordered = _panel({"Random": random, "Mixed": mixed})
    assert colours["Mixed 1.00"] == reordered["Mixed 1.00"] == METHODS["mixed"].color
    assert colours["Random 0.30"] == reordered["Random 0.30"] != colours["Mixed 1.00"]
