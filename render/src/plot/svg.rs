//! An SVG writer for plotters whose data marks carry a class.
//!
//! plotters' own SVG backend writes every shape alike, so nothing in its
//! output tells a data point from a tick mark. The figures here set a
//! [`MarkClass`] around each data layer and this backend writes it on every
//! element drawn meanwhile (`<circle class="pt" .../>`), which lets a
//! stylesheet restyle the data and lets tests count exactly the points,
//! cells and lines a figure shows. The output is also leaner than
//! plotters' (attributes equal to SVG defaults are left out), which
//! matters for a 48 000-dot bifurcation diagram. Text stays text, laid out
//! with the metrics of the embedded DejaVu Sans and named first in
//! `font-family`, so widths match wherever that font is installed and
//! degrade gracefully where it is not.

use plotters_backend::text_anchor::{HPos, VPos};
use plotters_backend::{
    BackendColor, BackendCoord, BackendStyle, BackendTextStyle, DrawingBackend, DrawingErrorKind,
    FontStyle, FontTransform,
};
use std::cell::Cell;
use std::fmt::Write as _;
use std::rc::Rc;

/// The class written on the elements drawn while it is set. Cloned handles
/// share one value, so the figure code keeps one while the backend owns
/// another.
#[derive(Debug, Clone, Default)]
pub(crate) struct MarkClass(Rc<Cell<Option<&'static str>>>);

impl MarkClass {
    pub fn set(&self, class: Option<&'static str>) {
        self.0.set(class);
    }

    fn get(&self) -> Option<&'static str> {
        self.0.get()
    }
}

/// ab_glyph scales a font so that ascent minus descent spans the requested
/// size; SVG's font-size is the em. DejaVu Sans: (1901 + 483) / 2048.
const SIZE_PER_EM: f64 = 2384.0 / 2048.0;

/// The family the embedded font is registered under with plotters.
pub(crate) const FAMILY: &str = "sans-serif";
const SVG_FAMILY: &str = "'DejaVu Sans', Verdana, Arial, sans-serif";

#[derive(Debug)]
pub(crate) struct SvgBackend<'a> {
    out: &'a mut String,
    size: (u32, u32),
    class: MarkClass,
    finished: bool,
}

impl<'a> SvgBackend<'a> {
    /// Starts a document of `size` pixels with a `<title>`.
    pub fn new(out: &'a mut String, size: (u32, u32), class: MarkClass, title: &str) -> Self {
        let (w, h) = size;
        // Writing to a String cannot fail.
        let _ = write!(
            out,
            "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n\
             <svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" \
             viewBox=\"0 0 {w} {h}\" font-family=\"{SVG_FAMILY}\">\n<title>"
        );
        escape_into(out, title);
        out.push_str("</title>\n");
        Self {
            out,
            size,
            class,
            finished: false,
        }
    }

    fn open(&mut self, tag: &str) -> Result<(), DrawingErrorKind<std::fmt::Error>> {
        write!(self.out, "<{tag}").map_err(DrawingErrorKind::DrawingError)?;
        if let Some(class) = self.class.get() {
            write!(self.out, " class=\"{class}\"").map_err(DrawingErrorKind::DrawingError)?;
        }
        Ok(())
    }

    fn attr(&mut self, name: &str, value: impl std::fmt::Display) -> Result<(), Error> {
        write!(self.out, " {name}=\"{value}\"").map_err(DrawingErrorKind::DrawingError)
    }

    fn paint(&mut self, property: &str, color: BackendColor) -> Result<(), Error> {
        let (r, g, b) = color.rgb;
        write!(self.out, " {property}=\"#{r:02x}{g:02x}{b:02x}\"")
            .map_err(DrawingErrorKind::DrawingError)?;
        if color.alpha < 1.0 {
            self.attr(
                &format!("{property}-opacity"),
                format_args!("{:.3}", color.alpha),
            )?;
        }
        Ok(())
    }

    fn stroke<S: BackendStyle>(&mut self, style: &S) -> Result<(), Error> {
        self.paint("stroke", style.color())?;
        if style.stroke_width() != 1 {
            self.attr("stroke-width", style.stroke_width())?;
        }
        Ok(())
    }

    fn points<I: IntoIterator<Item = BackendCoord>>(&mut self, path: I) -> Result<(), Error> {
        self.out.push_str(" points=\"");
        for (i, (x, y)) in path.into_iter().enumerate() {
            let sep = if i == 0 { "" } else { " " };
            write!(self.out, "{sep}{x},{y}").map_err(DrawingErrorKind::DrawingError)?;
        }
        self.out.push('"');
        Ok(())
    }

    fn close(&mut self) {
        self.out.push_str("/>\n");
    }
}

type Error = DrawingErrorKind<std::fmt::Error>;

fn escape_into(out: &mut String, text: &str) {
    for c in text.chars() {
        match c {
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '&' => out.push_str("&amp;"),
            '"' => out.push_str("&quot;"),
            other => out.push(other),
        }
    }
}

impl DrawingBackend for SvgBackend<'_> {
    type ErrorType = std::fmt::Error;

    fn get_size(&self) -> (u32, u32) {
        self.size
    }

    fn ensure_prepared(&mut self) -> Result<(), Error> {
        Ok(())
    }

    fn present(&mut self) -> Result<(), Error> {
        if !self.finished {
            self.out.push_str("</svg>\n");
            self.finished = true;
        }
        Ok(())
    }

    fn draw_pixel(&mut self, point: BackendCoord, color: BackendColor) -> Result<(), Error> {
        if color.alpha == 0.0 {
            return Ok(());
        }
        self.open("rect")?;
        self.attr("x", point.0)?;
        self.attr("y", point.1)?;
        self.out.push_str(" width=\"1\" height=\"1\"");
        self.paint("fill", color)?;
        self.close();
        Ok(())
    }

    fn draw_line<S: BackendStyle>(
        &mut self,
        from: BackendCoord,
        to: BackendCoord,
        style: &S,
    ) -> Result<(), Error> {
        if style.color().alpha == 0.0 {
            return Ok(());
        }
        self.open("line")?;
        self.attr("x1", from.0)?;
        self.attr("y1", from.1)?;
        self.attr("x2", to.0)?;
        self.attr("y2", to.1)?;
        self.stroke(style)?;
        self.close();
        Ok(())
    }

    fn draw_rect<S: BackendStyle>(
        &mut self,
        upper_left: BackendCoord,
        bottom_right: BackendCoord,
        style: &S,
        fill: bool,
    ) -> Result<(), Error> {
        if style.color().alpha == 0.0 {
            return Ok(());
        }
        self.open("rect")?;
        self.attr("x", upper_left.0)?;
        self.attr("y", upper_left.1)?;
        self.attr("width", bottom_right.0 - upper_left.0)?;
        self.attr("height", bottom_right.1 - upper_left.1)?;
        if fill {
            // Anti-aliased edges of abutting cells show the background
            // through as hairlines.
            self.out.push_str(" shape-rendering=\"crispEdges\"");
            self.paint("fill", style.color())?;
        } else {
            self.out.push_str(" fill=\"none\"");
            self.stroke(style)?;
        }
        self.close();
        Ok(())
    }

    fn draw_path<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        path: I,
        style: &S,
    ) -> Result<(), Error> {
        if style.color().alpha == 0.0 {
            return Ok(());
        }
        self.open("polyline")?;
        self.out
            .push_str(" fill=\"none\" stroke-linejoin=\"round\"");
        self.stroke(style)?;
        self.points(path)?;
        self.close();
        Ok(())
    }

    fn fill_polygon<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        path: I,
        style: &S,
    ) -> Result<(), Error> {
        if style.color().alpha == 0.0 {
            return Ok(());
        }
        self.open("polygon")?;
        self.paint("fill", style.color())?;
        self.points(path)?;
        self.close();
        Ok(())
    }

    fn draw_circle<S: BackendStyle>(
        &mut self,
        center: BackendCoord,
        radius: u32,
        style: &S,
        fill: bool,
    ) -> Result<(), Error> {
        if style.color().alpha == 0.0 {
            return Ok(());
        }
        self.open("circle")?;
        self.attr("cx", center.0)?;
        self.attr("cy", center.1)?;
        self.attr("r", radius)?;
        if fill {
            self.paint("fill", style.color())?;
        } else {
            self.out.push_str(" fill=\"none\"");
            self.stroke(style)?;
        }
        self.close();
        Ok(())
    }

    fn draw_text<S: BackendTextStyle>(
        &mut self,
        text: &str,
        style: &S,
        pos: BackendCoord,
    ) -> Result<(), Error> {
        let color = style.color();
        if color.alpha == 0.0 {
            return Ok(());
        }
        let anchor = match style.anchor().h_pos {
            HPos::Left => "start",
            HPos::Right => "end",
            HPos::Center => "middle",
        };
        let dy = match style.anchor().v_pos {
            VPos::Top => "0.76em",
            VPos::Center => "0.35em",
            VPos::Bottom => "-0.24em",
        };
        self.open("text")?;
        self.attr("x", pos.0)?;
        self.attr("y", pos.1)?;
        self.attr("dy", dy)?;
        if anchor != "start" {
            self.attr("text-anchor", anchor)?;
        }
        self.attr(
            "font-size",
            format_args!("{:.1}", style.size() / SIZE_PER_EM),
        )?;
        let family = style.family();
        if family.as_str() != FAMILY {
            self.attr("font-family", family.as_str())?;
        }
        match style.style() {
            FontStyle::Normal => {}
            FontStyle::Bold => self.attr("font-weight", "bold")?,
            other => self.attr("font-style", other.as_str())?,
        }
        let rotation = match style.transform() {
            FontTransform::Rotate90 => Some(90),
            FontTransform::Rotate180 => Some(180),
            FontTransform::Rotate270 => Some(270),
            FontTransform::None => None,
        };
        if let Some(angle) = rotation {
            self.attr(
                "transform",
                format_args!("rotate({angle}, {}, {})", pos.0, pos.1),
            )?;
        }
        self.paint("fill", color)?;
        self.out.push('>');
        escape_into(self.out, text);
        self.out.push_str("</text>\n");
        Ok(())
    }
}
