//! Drawing products onto a canvas: a signed distance per shape gives anti-aliased edges and the exact
//! binary mask; shading (bevels, cylinders, wrinkles, highlights), perspective lean and soft shadows
//! make them read as objects. The canvas also records which instance owns each pixel, so visible masks
//! come out after occlusion by everything drawn later.

use super::color::{self, Rgb};
use super::noise::Fbm;
use super::product::{Shape, Sku};
use super::texture::Texture;

pub const NO_OWNER: u16 = u16::MAX;

/// An RGB float image plus, per pixel, the index of the topmost instance covering it.
#[derive(Debug, Clone)]
pub struct Canvas {
    pub w: usize,
    pub h: usize,
    pub rgb: Vec<Rgb>,
    pub owner: Vec<u16>,
}

impl Canvas {
    pub fn new(w: usize, h: usize, fill: Rgb) -> Self {
        Self {
            w,
            h,
            rgb: vec![fill; w * h],
            owner: vec![NO_OWNER; w * h],
        }
    }
}

/// Scene-wide light: shadows fall along `dir`, `length` pixels per pixel of height.
#[derive(Debug, Clone, Copy)]
pub struct Lighting {
    pub dir: [f32; 2],
    pub length: f32,
    pub strength: f32,
    pub softness: f32,
}

/// One instance to draw.
#[derive(Debug, Clone)]
pub struct Item<'a> {
    pub sku: &'a Sku,
    pub cx: f32,
    pub cy: f32,
    pub angle: f32,
    /// Pixels per reference pixel (camera distance, image size).
    pub scale: f32,
    /// Extra height above the floor (stacked on other items), in reference pixels.
    pub lift: f32,
    /// Where the camera looks from, for the perspective lean of tall items.
    pub camera: [f32; 2],
    /// Camera height in image pixels: lean = offset from the camera * item height / camera height.
    pub camera_height: f32,
    pub brightness: f32,
    /// Seed of per-instance detail (bag wrinkles).
    pub seed: u32,
}

/// An item's geometry in its own frame (u along the long axis, v across).
struct Geom {
    cx: f32,
    cy: f32,
    c: f32,
    s: f32,
    hw: f32,
    hh: f32,
    /// Offset from the top face to the base, in the local frame (the sides visible to the camera).
    base: [f32; 2],
    /// The light direction in the local frame.
    light: [f32; 2],
    radius: f32,
}

impl Geom {
    fn new(item: &Item, light: &Lighting) -> Self {
        let (s, c) = item.angle.sin_cos();
        let hw = item.sku.half[0] * item.scale;
        let hh = item.sku.half[1] * item.scale;
        let tall = match item.sku.shape {
            Shape::Box | Shape::Upright { .. } => item.sku.height,
            _ => 0.0,
        };
        let k = (tall + item.lift) * item.scale / item.camera_height;
        // The top face sits farther from the image centre than the base: base = top - lean.
        let lean = [
            (item.cx - item.camera[0]) * k,
            (item.cy - item.camera[1]) * k,
        ];
        let base = if tall > 0.0 {
            [-(lean[0] * c + lean[1] * s), -(-lean[0] * s + lean[1] * c)]
        } else {
            [0.0; 2]
        };
        let ld = [-light.dir[0], -light.dir[1]];
        let light_local = [ld[0] * c + ld[1] * s, -ld[0] * s + ld[1] * c];
        let wob: f32 = item.sku.wobble.iter().map(|w| w.0).sum();
        let radius = (hw * hw + hh * hh).sqrt() * (1.0 + wob) + (base[0].hypot(base[1])) + 2.0;
        Self {
            cx: item.cx,
            cy: item.cy,
            c,
            s,
            hw,
            hh,
            base,
            light: light_local,
            radius,
        }
    }

    #[inline]
    fn local(&self, x: f32, y: f32) -> (f32, f32) {
        let (dx, dy) = (x - self.cx, y - self.cy);
        (dx * self.c + dy * self.s, -dx * self.s + dy * self.c)
    }
}

fn rounded_rect(u: f32, v: f32, hw: f32, hh: f32, r: f32) -> f32 {
    let qx = u.abs() - hw + r;
    let qy = v.abs() - hh + r;
    qx.max(0.0).hypot(qy.max(0.0)) + qx.max(qy).min(0.0) - r
}

/// Signed distance (px, negative inside) to the rectangle swept from the top face to the base: the
/// convex hull, as the max over its six edge half-planes.
fn swept_rect(u: f32, v: f32, hw: f32, hh: f32, r: f32, base: [f32; 2]) -> f32 {
    let (hw, hh) = (hw - r, hh - r);
    let len = base[0].hypot(base[1]);
    let mut d = f32::MIN;
    let mut plane = |n: [f32; 2]| {
        let support =
            hw * n[0].abs() + hh * n[1].abs() + (base[0] * n[0] + base[1] * n[1]).max(0.0);
        d = d.max(u * n[0] + v * n[1] - support);
    };
    plane([1.0, 0.0]);
    plane([-1.0, 0.0]);
    plane([0.0, 1.0]);
    plane([0.0, -1.0]);
    if len > 1e-3 {
        plane([-base[1] / len, base[0] / len]);
        plane([base[1] / len, -base[0] / len]);
    }
    d - r
}

fn segment_distance(u: f32, v: f32, b: [f32; 2]) -> f32 {
    let l2 = b[0] * b[0] + b[1] * b[1];
    let t = if l2 > 1e-6 {
        ((u * b[0] + v * b[1]) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (u - t * b[0]).hypot(v - t * b[1])
}

/// Radius profile of a lying item along its axis (bottles narrow to a neck and cap).
#[inline]
fn lying_radius(u: f32, hw: f32, hh: f32, bottle: bool) -> f32 {
    if !bottle {
        return hh;
    }
    let x = u / hw;
    if x < 0.45 {
        hh
    } else if x < 0.68 {
        let t = (x - 0.45) / 0.23;
        hh * (1.0 - 0.62 * t * t * (3.0 - 2.0 * t))
    } else if x < 0.86 {
        hh * 0.38
    } else {
        hh * 0.46
    }
}

struct Shader<'a> {
    sku: &'a Sku,
    face: &'a Texture,
    /// Mean artwork colour (tints plain metal lids).
    face_mean: Rgb,
    g: Geom,
    brightness: f32,
    wrinkles: Fbm,
    scale: f32,
}

impl Shader<'_> {
    /// Signed distance of the top surface only.
    #[inline]
    fn sdf_top(&self, u: f32, v: f32) -> f32 {
        let (hw, hh) = (self.g.hw, self.g.hh);
        match self.sku.shape {
            Shape::Box => rounded_rect(u, v, hw, hh, self.sku.corner * hh),
            Shape::Upright { .. } => u.hypot(v) - hw,
            Shape::Lying { bottle } => {
                let r = lying_radius(u, hw, hh, bottle);
                let ends = if bottle {
                    u.abs() - hw
                } else {
                    rounded_rect(u, v, hw, hh, 0.2 * hh)
                };
                (v.abs() - r).max(ends)
            }
            Shape::Bag { .. } => {
                let (x, y) = (u / hw, v / hh);
                let n = self.sku.roundness;
                let q = (x.abs().powf(n) + y.abs().powf(n)).powf(1.0 / n);
                let phi = y.atan2(x);
                let w = &self.sku.wobble;
                let rr = 1.0
                    + w[0].0 * (2.0 * phi + w[0].1).cos()
                    + w[1].0 * (3.0 * phi + w[1].1).cos()
                    + w[2].0 * (5.0 * phi + w[2].1).cos();
                (q - rr) * hw.min(hh)
            }
        }
    }

    /// Signed distance of everything the camera sees of the item (top and visible sides).
    #[inline]
    fn sdf_full(&self, u: f32, v: f32) -> f32 {
        let top = self.sdf_top(u, v);
        match self.sku.shape {
            Shape::Box => top.min(swept_rect(
                u,
                v,
                self.g.hw,
                self.g.hh,
                self.sku.corner * self.g.hh,
                self.g.base,
            )),
            Shape::Upright { .. } => top.min(segment_distance(u, v, self.g.base) - self.g.hw),
            _ => top,
        }
    }

    fn color(&self, u: f32, v: f32, top: f32) -> Rgb {
        let g = &self.g;
        let sku = self.sku;
        let light = g.light;
        let b = self.brightness;
        match sku.shape {
            Shape::Box => {
                let (nu, nv) = (u / g.hw, v / g.hh);
                let tex = self.face.sample(0.5 + 0.5 * nu, 0.5 + 0.5 * nv);
                if top > 0.0 {
                    // A visible side: the print near that edge, darker, lit by its facing.
                    let edge = self.face.sample(
                        (0.5 + 0.5 * nu).clamp(0.0, 1.0),
                        (0.5 + 0.5 * nv).clamp(0.0, 1.0),
                    );
                    let bl = g.base[0].hypot(g.base[1]).max(1e-3);
                    let facing = -(g.base[0] * light[0] + g.base[1] * light[1]) / bl;
                    return color::scale(
                        color::mix(edge, sku.material, 0.3),
                        b * (0.55 + 0.2 * facing),
                    );
                }
                let inside = -top;
                let bevel = 0.07 * g.hh + 1.5 * self.scale;
                let mut shade = 1.0 + 0.08 * (nu * light[0] + nv * light[1]);
                if inside < bevel {
                    let n = if nu.abs() > nv.abs() {
                        [nu.signum(), 0.0]
                    } else {
                        [0.0, nv.signum()]
                    };
                    let t = 1.0 - inside / bevel;
                    shade *= 1.0 + 0.3 * t * (n[0] * light[0] + n[1] * light[1]) - 0.08 * t;
                }
                let spec = self.highlight(nu - 0.35 * light[0], nv - 0.35 * light[1], 0.35);
                color::mix(color::scale(tex, b * shade), [1.0; 3], spec * 0.4)
            }
            Shape::Upright { printed_lid } => {
                let r = u.hypot(v) / g.hw;
                if top > 0.0 {
                    let phi = v.atan2(u);
                    let tex = self.face.sample(0.5 + phi / std::f32::consts::TAU, 0.5);
                    return color::scale(tex, b * 0.6);
                }
                let lit = (u * light[0] + v * light[1]) / (g.hw * r.max(1e-3));
                if r > 0.93 {
                    // The rim: bright where it faces the light.
                    let rim = 0.8 + 0.35 * lit;
                    let c = if printed_lid {
                        sku.accent
                    } else {
                        sku.material
                    };
                    color::scale(color::mix(c, sku.material, 0.3), b * rim)
                } else if r > 0.9 {
                    color::scale(
                        if printed_lid {
                            sku.accent
                        } else {
                            sku.material
                        },
                        b * 0.7,
                    )
                } else if printed_lid {
                    let tex = self.face.sample(0.5 + 0.5 * u / g.hw, 0.5 + 0.5 * v / g.hw);
                    let spec =
                        self.highlight(u / g.hw - 0.3 * light[0], v / g.hw - 0.3 * light[1], 0.3);
                    color::mix(color::scale(tex, b), [1.0; 3], spec * 0.35)
                } else {
                    // Metal lid with a ring and a tab; the brand shows only as a tint.
                    let ring = if (r - 0.55).abs() < 0.04 { 0.8 } else { 1.0 };
                    let tab = if (u / g.hw + 0.25).abs() < 0.18 && (v / g.hw).abs() < 0.12 {
                        1.15
                    } else {
                        1.0
                    };
                    let tint = color::mix(sku.material, self.face_mean, 0.25);
                    color::scale(
                        tint,
                        b * ring * tab * (0.9 + 0.15 * (u * light[0] + v * light[1]) / g.hw),
                    )
                }
            }
            Shape::Lying { bottle } => {
                let r = lying_radius(u, g.hw, g.hh, bottle);
                let n = (v / r).clamp(-1.0, 1.0);
                let across = n * light[1].signum();
                let shade = 0.5 + 0.5 * (1.0 - n * n).sqrt() + 0.15 * across;
                let spec = sku.gloss * (-((n + 0.45 * light[1].signum()) / 0.13).powi(2)).exp();
                let x = u / g.hw;
                let label_end = if bottle { 0.45 } else { 0.92 };
                let base = if x > 0.86 && bottle {
                    sku.accent
                } else if x < label_end && x > -0.92 {
                    let tu = (x + 1.0) / (label_end + 1.0);
                    self.face.sample(tu, 0.5 + n.asin() / std::f32::consts::PI)
                } else {
                    sku.material
                };
                color::mix(color::scale(base, b * shade), [1.0; 3], spec * 0.5)
            }
            Shape::Bag { crimped } => {
                let s = self.scale.max(0.3);
                let wr = self.wrinkles.at(u / s, v / s);
                let warp = 0.03 * (wr - 0.5);
                let tex = self
                    .face
                    .sample(0.5 + 0.5 * u / g.hw + warp, 0.5 + 0.5 * v / g.hh + warp);
                let inside = (-top).max(0.0);
                let puff = 0.6 + 0.4 * (inside / (0.35 * g.hh)).min(1.0).sqrt();
                let mut shade = b * puff * (0.8 + 0.4 * wr);
                let mut c = tex;
                if crimped && (u / g.hw).abs() > 0.84 {
                    shade *= 0.92 + 0.1 * (v / s * 1.3).sin();
                    c = color::mix(c, sku.material, 0.5);
                }
                let sheen = sku.gloss * ((wr - 0.58) * 4.0).clamp(0.0, 1.0);
                color::mix(color::scale(c, shade), [1.0; 3], sheen * 0.45)
            }
        }
    }

    /// A soft specular spot of width `w` (normalised units) around the origin of (x, y).
    #[inline]
    fn highlight(&self, x: f32, y: f32, w: f32) -> f32 {
        self.sku.gloss * (-(x * x + y * y) / (w * w)).exp()
    }
}

/// Pixel bounds [x0, x1) x [y0, y1) of a disc, clipped to the canvas.
fn bounds(cx: f32, cy: f32, r: f32, w: usize, h: usize) -> (usize, usize, usize, usize) {
    let x0 = (cx - r).floor().max(0.0) as usize;
    let y0 = (cy - r).floor().max(0.0) as usize;
    let x1 = ((cx + r).ceil().max(0.0) as usize).min(w);
    let y1 = ((cy + r).ceil().max(0.0) as usize).min(h);
    (x0, x1.max(x0), y0, y1.max(y0))
}

/// Casts the item's shadow, then draws it on top of everything so far, claiming the pixels it covers
/// for `owner`. Returns how many pixels of the canvas the item covers (its unoccluded area).
pub fn draw_item(canvas: &mut Canvas, item: &Item, light: &Lighting, owner: u16) -> usize {
    let g = Geom::new(item, light);
    let shader = Shader {
        sku: item.sku,
        face: item.sku.face_for(2.0 * g.hw),
        face_mean: item.sku.face_mips.last().unwrap_or(&item.sku.face).mean(),
        brightness: item.brightness,
        wrinkles: Fbm {
            seed: item.seed,
            frequency: 1.0 / 14.0,
            octaves: 2,
        },
        scale: item.scale,
        g,
    };
    let g = &shader.g;
    let tall = match item.sku.shape {
        Shape::Box | Shape::Upright { .. } => item.sku.height,
        _ => item.sku.height * 0.5,
    };
    let sl = (tall + item.lift) * item.scale * light.length;
    let (sx, sy) = (light.dir[0] * sl, light.dir[1] * sl);
    let soft = light.softness * item.scale + 0.15 * sl;
    let contact = 3.0 * item.scale;

    // Shadow: a soft, offset copy of the silhouette plus a tight contact shadow.
    let reach = g.radius + soft + sl + contact;
    let (x0, x1, y0, y1) = bounds(g.cx + sx * 0.5, g.cy + sy * 0.5, reach, canvas.w, canvas.h);
    for y in y0..y1 {
        for x in x0..x1 {
            let (px, py) = (x as f32 + 0.5, y as f32 + 0.5);
            let (u, v) = g.local(px - sx, py - sy);
            let d = shader.sdf_full(u, v);
            let a = light.strength * smoothstep(soft, -soft, d);
            let (u2, v2) = g.local(px, py);
            let d2 = shader.sdf_full(u2, v2);
            let ao = 0.3 * smoothstep(contact, 0.0, d2);
            let k = 1.0 - a.max(ao);
            let p = &mut canvas.rgb[y * canvas.w + x];
            *p = color::scale(*p, k);
        }
    }

    let (x0, x1, y0, y1) = bounds(g.cx, g.cy, g.radius, canvas.w, canvas.h);
    let mut area = 0;
    for y in y0..y1 {
        for x in x0..x1 {
            let (u, v) = g.local(x as f32 + 0.5, y as f32 + 0.5);
            let d = shader.sdf_full(u, v);
            if d >= 0.5 {
                continue;
            }
            let alpha = (0.5 - d).min(1.0);
            let c = shader.color(u, v, shader.sdf_top(u, v));
            let i = y * canvas.w + x;
            canvas.rgb[i] = color::mix(canvas.rgb[i], c, alpha);
            if d < 0.0 {
                canvas.owner[i] = owner;
                area += 1;
            }
        }
    }
    area
}

#[inline]
fn smoothstep(e0: f32, e1: f32, x: f32) -> f32 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn swept_rect_matches_rect_without_lean_and_grows_with_it() {
        for (u, v) in [(0.0, 0.0), (12.0, 3.0), (-9.0, 7.5), (20.0, 20.0)] {
            let a = rounded_rect(u, v, 10.0, 6.0, 0.0);
            let b = swept_rect(u, v, 10.0, 6.0, 0.0, [0.0, 0.0]);
            assert!(
                (a - b).abs() < 1e-4 || (a > 0.0 && b > 0.0 && b <= a + 1e-4),
                "{u},{v}: {a} {b}"
            );
        }
        // A point beside the base, outside the top face, is inside the swept hull.
        assert!(rounded_rect(14.0, 0.0, 10.0, 6.0, 0.0) > 0.0);
        assert!(swept_rect(14.0, 0.0, 10.0, 6.0, 0.0, [5.0, 0.0]) < 0.0);
        assert!(swept_rect(-14.0, 0.0, 10.0, 6.0, 0.0, [5.0, 0.0]) > 0.0);
    }
}
