fn main() {
    println!("skupatch");
}
