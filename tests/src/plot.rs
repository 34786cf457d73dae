//! Plots for benchmarks and reports: PNG line charts through plotters.

use std::path::Path;

use plotters::prelude::*;

use anyhow::{anyhow, Result};

/// One named curve: (x, y) points.
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

/// One panel of a figure: a title and its curves.
pub struct Panel {
    pub title: String,
    pub series: Vec<Series>,
}

/// Matplotlib's tab10 then the light half of tab20: a query's 13 stages get 13 colours.
const PALETTE: [RGBColor; 16] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
    RGBColor(174, 199, 232),
    RGBColor(255, 187, 120),
    RGBColor(152, 223, 138),
    RGBColor(255, 152, 150),
    RGBColor(197, 176, 213),
    RGBColor(196, 156, 148),
];

/// The series legend of every figure: lower right, on a translucent white box.
fn draw_legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(chart: &mut ChartContext<'a, DB, CT>) -> std::result::Result<(), String> {
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(|e| e.to_string())
}

/// Side-by-side line charts sharing axis labels and ranges, written as a PNG.
pub fn line_panels(path: &Path, panels: &[Panel], x_label: &str, y_label: &str, x_range: (f64, f64), y_range: (f64, f64)) -> Result<()> {
    let fail = |e: String| anyhow!("cannot draw {}: {e}", path.display());
    let width = 480 * panels.len().max(1) as u32;
    let root = BitMapBackend::new(path, (width, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(e.to_string()))?;
    let areas = root.split_evenly((1, panels.len().max(1)));
    for (panel, area) in panels.iter().zip(areas.iter()) {
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(x_range.0..x_range.1, y_range.0..y_range.1)
            .map_err(|e| fail(e.to_string()))?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(|e| fail(e.to_string()))?;
        for (k, s) in panel.series.iter().enumerate() {
            let color = PALETTE[k % PALETTE.len()];
            chart
                .draw_series(LineSeries::new(s.points.iter().copied(), color.stroke_width(2)))
                .map_err(|e| fail(e.to_string()))?
                .label(s.name.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2)));
            chart
                .draw_series(s.points.iter().map(|&p| Circle::new(p, 3, color.filled())))
                .map_err(|e| fail(e.to_string()))?;
        }
        draw_legend(&mut chart).map_err(fail)?;
    }
    root.present().map_err(|e| fail(e.to_string()))?;
    Ok(())
}

/// Horizontal stacked bars: one bar per category, one segment per part (`values[part][category]`),
/// written as a PNG. For time splits, e.g. the stages of a query.
pub fn stacked_bars(path: &Path, title: &str, categories: &[String], parts: &[String], values: &[Vec<f64>], x_label: &str) -> Result<()> {
    let fail = |e: String| anyhow!("cannot draw {}: {e}", path.display());
    if values.len() != parts.len() || values.iter().any(|v| v.len() != categories.len()) {
        return Err(fail(format!("{} parts x {} categories expected", parts.len(), categories.len())));
    }
    let totals: Vec<f64> = (0..categories.len()).map(|c| values.iter().map(|v| v[c]).sum()).collect();
    let max = totals.iter().copied().fold(0.0, f64::max).max(1e-9) * 1.05;
    // The legend is a column of its own beside the bars (one row per part), so that it
    // never covers a bar however many parts there are.
    const LEGEND_WIDTH: u32 = 200;
    const LEGEND_ROW: i32 = 18;
    let height = (120 + 34 * categories.len() as u32).max(60 + LEGEND_ROW as u32 * parts.len() as u32);
    let root = BitMapBackend::new(path, (1000 + LEGEND_WIDTH, height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(e.to_string()))?;
    let (plot_area, legend_area) = root.split_horizontally(1000);
    let n = categories.len();
    let mut chart = ChartBuilder::on(&plot_area)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(220)
        .build_cartesian_2d(0.0..max, 0.0..n as f64)
        .map_err(|e| fail(e.to_string()))?;
    let labels: Vec<String> = categories.to_vec();
    chart
        .configure_mesh()
        .disable_y_mesh()
        .x_desc(x_label)
        .y_labels(n.max(1) * 2 + 1)
        .y_label_formatter(&|y| {
            // Labels sit at the bar centres (i + 0.5); bar i is drawn from the top.
            let i = (y - 0.5).round();
            if (y - 0.5 - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < n { labels[n - 1 - i as usize].clone() } else { String::new() }
        })
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| fail(e.to_string()))?;
    for (p, name) in parts.iter().enumerate() {
        let color = PALETTE[p % PALETTE.len()];
        let bars = (0..n).map(|c| {
            let start: f64 = values[..p].iter().map(|v| v[c]).sum();
            let row = (n - 1 - c) as f64;
            Rectangle::new([(start, row + 0.15), (start + values[p][c], row + 0.85)], color.filled())
        });
        chart.draw_series(bars).map_err(|e| fail(e.to_string()))?;
        // The parts in the order they are stacked, left to right.
        let y = 40 + LEGEND_ROW * p as i32;
        legend_area.draw(&Rectangle::new([(8, y - 6), (24, y + 6)], color.filled())).map_err(|e| fail(e.to_string()))?;
        legend_area.draw(&Text::new(name.clone(), (32, y - 7), ("sans-serif", 14))).map_err(|e| fail(e.to_string()))?;
    }
    root.present().map_err(|e| fail(e.to_string()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stacked_bars_draw_each_part_in_proportion() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bars.png");
        let categories = vec!["a".to_string(), "b".to_string()];
        let parts = vec!["first".to_string(), "second".to_string()];
        // Bar a: 3 + 1; bar b: 0 + 2.
        stacked_bars(&path, "t", &categories, &parts, &[vec![3.0, 0.0], vec![1.0, 2.0]], "s").unwrap();
        let img = ::image::open(&path).unwrap().to_rgb8();
        let count = |c: RGBColor| img.pixels().filter(|p| p.0 == [c.0, c.1, c.2]).count() as f64;
        let (first, second) = (count(PALETTE[0]), count(PALETTE[1]));
        // Areas go as the values (3 against 1 + 2 = 3), less the small legend swatches.
        assert!(first > 1000.0 && second > 1000.0, "{first} {second}");
        assert!((first / second - 1.0).abs() < 0.15, "{first} {second}");
        assert!(stacked_bars(&path, "t", &categories, &parts, &[vec![1.0]], "s").is_err(), "mismatched values are refused");
    }
}
